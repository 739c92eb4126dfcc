/* Board support for QEMU's mps2-an386: vector table, reset (FPU on, .data copied, .bss zeroed, stack painted),
 * UART0 (CMSDK APB UART at 0x40004000, receive interrupt IRQ 0), SysTick, HardFault report. */
#include "bsp.h"

#include "pil.h"
#include "slcan.h"

#define REG(addr) (*(volatile uint32_t *)(addr))
/* CMSDK APB UART0 */
#define UART0 0x40004000u
#define UART_DATA REG(UART0 + 0x00u)
#define UART_STATE REG(UART0 + 0x04u)
#define UART_CTRL REG(UART0 + 0x08u)
#define UART_INTCLEAR REG(UART0 + 0x0Cu)
#define UART_BAUDDIV REG(UART0 + 0x10u)
#define UART_STATE_TXFULL 1u
#define UART_STATE_RXFULL 2u
#define UART_CTRL_TXEN 1u
#define UART_CTRL_RXEN 2u
#define UART_CTRL_RXINTEN 8u
#define UART_INT_RX 2u
/* System control space */
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define NVIC_ISER0 REG(0xE000E100u)
#define SCB_CPACR REG(0xE000ED88u)
/* CMSDK APB timer 0 */
#define TIMER0_CTRL REG(0x40000000u)
#define TIMER0_VALUE REG(0x40000004u)
#define TIMER0_RELOAD REG(0x40000008u)
#define SCB_CFSR REG(0xE000ED28u)
#define SCB_HFSR REG(0xE000ED2Cu)
#define SCB_MMFAR REG(0xE000ED34u)
#define SCB_BFAR REG(0xE000ED38u)

#define STACK_PAINT 0xA5C3E10Fu

extern uint32_t __data_load, __data_start, __data_end, __bss_start, __bss_end, __stack_limit, __stack_top;

static volatile uint8_t rx_ring[BSP_RX_RING];
static volatile uint32_t rx_head, rx_tail, rx_overruns;
static volatile uint32_t systick_ticks, systick_period;
static uint32_t timer_last;
static uint64_t timer_high;

void Reset_Handler(void);
void HardFault_Handler(void);
void bsp_hardfault_report(const uint32_t *frame, uint32_t exc_return);
static void default_handler(void);
static void uart0_rx_handler(void);
static void systick_handler(void);

/* The vector table: initial stack pointer, the system exceptions, then the external interrupts (UART0 RX = 0). */
__attribute__((section(".vectors"), used)) static void (*const vectors[16 + 32])(void) = {
    (void (*)(void))(&__stack_top), Reset_Handler, default_handler, HardFault_Handler, HardFault_Handler,
    HardFault_Handler, HardFault_Handler, 0, 0, 0, 0, default_handler, default_handler, 0, default_handler,
    systick_handler,
    uart0_rx_handler, default_handler, default_handler, default_handler, default_handler, default_handler,
    default_handler, default_handler, default_handler, default_handler, default_handler, default_handler,
    default_handler, default_handler, default_handler, default_handler, default_handler, default_handler,
    default_handler, default_handler, default_handler, default_handler, default_handler, default_handler,
    default_handler, default_handler, default_handler, default_handler, default_handler, default_handler,
    default_handler, default_handler,
};

/* Reset in C after the FPU is on (Reset_Handler): the compiler may use FPU registers anywhere, even in a copy. */
__attribute__((noreturn, used)) static void reset_c(void) {
    const uint32_t *src = &__data_load;
    for (uint32_t *dst = &__data_start; dst < &__data_end;) *dst++ = *src++;
    for (uint32_t *dst = &__bss_start; dst < &__bss_end;) *dst++ = 0u;
    /* paint the stack below this frame (64 bytes of margin for reset_c's own) */
    uint32_t sp;
    __asm volatile("mov %0, sp" : "=r"(sp));
    for (volatile uint32_t *w = &__stack_limit; (uint32_t)w < sp - 64u; ++w) *w = STACK_PAINT;
    UART_BAUDDIV = 16u; /* the smallest divisor the UART accepts; QEMU does not pace by it */
    UART_CTRL = UART_CTRL_TXEN | UART_CTRL_RXEN | UART_CTRL_RXINTEN;
    NVIC_ISER0 = 1u; /* UART0 RX */
    SYST_RVR = 0x00FFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* enabled, processor clock, no interrupt: a free-running counter */
    TIMER0_RELOAD = 0xFFFFFFFFu;
    TIMER0_VALUE = 0xFFFFFFFFu;
    TIMER0_CTRL = 1u; /* enabled, no interrupt: free-running */
    timer_last = 0xFFFFFFFFu;
    main();
    for (;;) __asm volatile("wfi");
}

/* Reset: the FPU first (CP10 and CP11 full access), then reset_c. */
__attribute__((naked)) void Reset_Handler(void) {
    __asm volatile(
        "ldr r0, =0xE000ED88\n"
        "ldr r1, [r0]\n"
        "orr r1, r1, #(0xF << 20)\n"
        "str r1, [r0]\n"
        "dsb\n"
        "isb\n"
        "b reset_c\n");
}

static void default_handler(void) {
    for (;;) __asm volatile("wfi");
}

/* The interrupt is cleared before the register is drained: a byte arriving after the drain raises it again
 * (cleared after the drain, such a byte would wait in the register with no interrupt to fetch it). */
static void uart0_rx_handler(void) {
    UART_INTCLEAR = UART_INT_RX;
    while (UART_STATE & UART_STATE_RXFULL) {
        uint8_t b = (uint8_t)UART_DATA;
        uint32_t head = rx_head;
        if (head - rx_tail < BSP_RX_RING) {
            rx_ring[head & (BSP_RX_RING - 1u)] = b;
            rx_head = head + 1u;
        } else {
            ++rx_overruns;
        }
    }
}

int bsp_uart_getc(void) {
    uint32_t tail = rx_tail;
    if (tail == rx_head) return -1;
    int b = rx_ring[tail & (BSP_RX_RING - 1u)];
    rx_tail = tail + 1u;
    return b;
}

void bsp_uart_write(const char *s, uint32_t n) {
    for (uint32_t i = 0; i < n; ++i) {
        while (UART_STATE & UART_STATE_TXFULL) {
        }
        UART_DATA = (uint8_t)s[i];
    }
}

void bsp_idle(uint32_t seen) {
    __asm volatile("cpsid i" ::: "memory");
    if (rx_tail == rx_head && systick_ticks == seen) __asm volatile("wfi"); /* a pending interrupt wakes it */
    __asm volatile("cpsie i" ::: "memory");
}

/* The first interrupt comes `first` counts after the start; from it on, one every `period` (the reload value
 * written in the handler takes effect at the next wrap). */
static void systick_handler(void) {
    if (systick_period) {
        SYST_RVR = systick_period - 1u;
        SYST_CVR = 0u; /* reload now from the new value (the wrap just past reloaded the old one) */
        systick_period = 0u;
    }
    ++systick_ticks;
}

void bsp_systick_start(uint32_t first, uint32_t period) {
    SYST_CSR = 0u;
    systick_ticks = 0u;
    systick_period = period;
    SYST_RVR = first - 1u;
    SYST_CVR = 0u;
    SYST_CSR = 7u; /* enabled, interrupt, processor clock */
}

void bsp_systick_stop(void) {
    SYST_CSR = 0u;
    SYST_RVR = 0x00FFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* back to the free-running counter */
}

uint32_t bsp_systick_ticks(void) { return systick_ticks; }

uint64_t bsp_time_counts(void) {
    uint32_t v = TIMER0_VALUE; /* counts down */
    if (v > timer_last) timer_high += 1ull << 32;
    timer_last = v;
    return timer_high + (0xFFFFFFFFu - v);
}

uint32_t bsp_rx_overruns(void) { return rx_overruns; }

uint32_t bsp_systick(void) { return SYST_CVR; }

uint32_t bsp_stack_size(void) { return (uint32_t)((uintptr_t)&__stack_top - (uintptr_t)&__stack_limit); }

uint32_t bsp_stack_used(void) {
    const volatile uint32_t *w = &__stack_limit;
    while (w < &__stack_top && *w == STACK_PAINT) ++w;
    return (uint32_t)((uintptr_t)&__stack_top - (uintptr_t)w);
}

/* HardFault (and the configurable faults, escalated): the stacked frame of MSP or PSP goes to the report. */
__attribute__((naked)) void HardFault_Handler(void) {
    __asm volatile(
        "tst lr, #4\n"
        "ite eq\n"
        "mrseq r0, msp\n"
        "mrsne r0, psp\n"
        "mov r1, lr\n"
        "b bsp_hardfault_report\n");
}

/* Three SLCAN frames on the fault IDs (slcan.h), sent polled with interrupts off: the stacked pc and lr, xPSR
 * and CFSR, HFSR and the fault address (BFAR or MMFAR when valid); then the core sleeps until reset. */
__attribute__((noreturn)) void bsp_hardfault_report(const uint32_t *frame, uint32_t exc_return) {
    __asm volatile("cpsid i" ::: "memory");
    uint32_t cfsr = SCB_CFSR, addr = 0u;
    if (cfsr & 0x8000u) addr = SCB_BFAR;        /* BFARVALID */
    else if (cfsr & 0x80u) addr = SCB_MMFAR;    /* MMARVALID */
    uint32_t words[6] = {frame[6], frame[5], frame[7], cfsr, SCB_HFSR, addr};
    (void)exc_return;
    for (uint32_t i = 0; i < 3u; ++i) {
        uint8_t data[8];
        for (uint32_t j = 0; j < 8u; ++j) data[j] = (uint8_t)(words[2u * i + j / 4u] >> (8u * (j % 4u)));
        slcan_send(PIL_ID_FAULT + i, 1, data, 8u);
    }
    for (;;) __asm volatile("wfi");
}
