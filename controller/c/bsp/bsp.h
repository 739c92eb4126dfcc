/* Board support for QEMU's mps2-an386 (Cortex-M4F): startup, the CMSDK APB UART0 with an interrupt-fed receive
 * ring, SysTick as a free-running counter, the painted stack and the HardFault report (bsp.c). */
#ifndef BSP_H
#define BSP_H

#include <stdint.h>

#define BSP_BOARD "mps2-an386"
#define BSP_CPU "cortex-m4f"
#define BSP_SYSTICK_HZ 25000000u /* SysTick on the processor clock */
#define BSP_RX_RING 4096u        /* bytes; a power of two */

/* The next received byte, or -1 when the ring is empty. */
int bsp_uart_getc(void);
/* Send bytes, waiting while the transmitter is full (polled). */
void bsp_uart_write(const char *s, uint32_t n);
/* Sleep until an interrupt when nothing was received and SysTick has not fired since it counted `seen` (no
 * byte or tick is missed between the check and the sleep). */
void bsp_idle(uint32_t seen);
/* Bytes the receive ring had no room for since reset. */
uint32_t bsp_rx_overruns(void);
/* SysTick's current value: it counts down from 0xFFFFFF at BSP_SYSTICK_HZ, so (a - b) & 0xFFFFFF is the time
 * from a to b. */
uint32_t bsp_systick(void);
/* Real time: SysTick interrupts, the first after `first` counts, then every `period` counts (both 1..2^24). */
void bsp_systick_start(uint32_t first, uint32_t period);
void bsp_systick_stop(void);
/* SysTick interrupts since bsp_systick_start. */
uint32_t bsp_systick_ticks(void);
/* Timer 0 (CMSDK APB timer, 25 MHz) counts since reset, free-running; call at least every 171 s (its wrap). */
uint64_t bsp_time_counts(void);
#define BSP_TIMER_HZ 25000000u

/* The deepest the stack has been since reset, in bytes (the painted words overwritten), and its size. */
uint32_t bsp_stack_used(void);
uint32_t bsp_stack_size(void);

/* Called by bsp.c once the hardware is up. */
int main(void);

#endif
