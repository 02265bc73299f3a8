/* STM32 USART (v3 register layout): CR1 +0x00, BRR +0x0C, ISR +0x1C (bit 7 TXFNF/TXE, bit 5
 * RXFNE/RXNE), RDR +0x24, TDR +0x28. USART1 secure alias 0x52001000. Assumes its kernel
 * clock is 64 MHz (HSI) and its pins are already routed (see startup.c). */
#include <stddef.h>

#include "uart.h"

#define USART1_BASE 0x52001000u
#define USART_REG(off) (*(volatile uint32_t *)(USART1_BASE + (off)))
#define USART_CR1 USART_REG(0x00u)
#define USART_BRR USART_REG(0x0Cu)
#define USART_ISR USART_REG(0x1Cu)
#define USART_RDR USART_REG(0x24u)
#define USART_TDR USART_REG(0x28u)
#define UART_KERNEL_HZ 64000000u
#define UART_BAUD 921600u /* what ST's validation firmware uses (REFERENCE.md sec. 1) */

void ev_uart_init(void)
{
    USART_CR1 = 0u;
    USART_BRR = (UART_KERNEL_HZ + UART_BAUD / 2u) / UART_BAUD;
    USART_CR1 = (1u << 3) | (1u << 2) | 1u; /* TE, RE, UE */
}

int ev_uart_putc(uint8_t c, uint32_t spins)
{
    while (!(USART_ISR & (1u << 7))) {
        if (spins-- == 0u) {
            return -1;
        }
    }
    USART_TDR = c;
    return 0;
}

int ev_uart_getc(uint32_t spins)
{
    while (!(USART_ISR & (1u << 5))) {
        if (spins-- == 0u) {
            return -1;
        }
    }
    return (int)(USART_RDR & 0xFFu);
}

void ev_uart_write(const uint8_t *buf, uint32_t n)
{
    uint32_t i;
    for (i = 0; i < n; ++i) {
        (void)ev_uart_putc(buf[i], 1000000u);
    }
}

/* newlib's stdout: printf from the harness goes to the UART. */
int _write(int fd, const char *buf, int n);
int _write(int fd, const char *buf, int n)
{
    (void)fd;
    ev_uart_write((const uint8_t *)buf, (uint32_t)n);
    return n;
}
