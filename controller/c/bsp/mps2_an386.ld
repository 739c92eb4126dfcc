/* Memory map of QEMU's mps2-an386 (Cortex-M4F): 4 MB of code memory at 0x0 (the vector table at its start) and
 * 4 MB of RAM at 0x20000000. The stack is the top STACK_SIZE bytes of .stack, painted at reset (bsp.c) so its
 * high-water mark can be read. */
ENTRY(Reset_Handler)

STACK_SIZE = 0x2000;

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
    RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 4M
}

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH

    .ARM.exidx : { *(.ARM.exidx*) } > FLASH

    . = ALIGN(8);
    __data_load = .;
    .data : AT(__data_load)
    {
        __data_start = .;
        *(.data*)
        . = ALIGN(8);
        __data_end = .;
    } > RAM

    .bss (NOLOAD) :
    {
        __bss_start = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(8);
        __bss_end = .;
    } > RAM

    .stack (NOLOAD) :
    {
        . = ALIGN(8);
        __stack_limit = .;
        . = . + STACK_SIZE;
        __stack_top = .;
    } > RAM

}
