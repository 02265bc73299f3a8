/* CMSDK UART: DATA +0, STATE +4 (bit0 TX full, bit1 RX full), CTRL +8 (bit0 TX en, bit1 RX en),
 * BAUDDIV +0x10. QEMU ignores the baud rate but requires BAUDDIV >= 16 to transmit. */
#include "uart.h"

#define UART0_BASE 0x49303000u
#define UART_REG(off) (*(volatile uint32_t *)(UART0_BASE + (off)))
#define UART_DATA UART_REG(0x00u)
#define UART_STATE UART_REG(0x04u)
#define UART_CTRL UART_REG(0x08u)
#define UART_BAUDDIV UART_REG(0x10u)

void ev_uart_init(void)
{
    UART_BAUDDIV = 16u;
    UART_CTRL = 3u;
}

int ev_uart_putc(uint8_t c, uint32_t spins)
{
    while (UART_STATE & 1u) {
        if (spins-- == 0u) {
            return -1;
        }
    }
    UART_DATA = c;
    return 0;
}

int ev_uart_getc(uint32_t spins)
{
    while (!(UART_STATE & 2u)) {
        if (spins-- == 0u) {
            return -1;
        }
    }
    return (int)(UART_DATA & 0xFFu);
}

void ev_uart_write(const uint8_t *buf, uint32_t n)
{
    uint32_t i;
    for (i = 0; i < n; ++i) {
        (void)ev_uart_putc(buf[i], 1000000u);
    }
}
