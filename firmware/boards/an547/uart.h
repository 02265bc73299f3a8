/* CMSDK APB UART0 of the MPS3 AN547 (QEMU mps3-an547): polled, every wait bounded. */
#ifndef EDGEVIO_UART_H
#define EDGEVIO_UART_H

#include <stdint.h>

void ev_uart_init(void);
/* Returns 0, or -1 if the transmitter stayed full for `spins` polls. */
int ev_uart_putc(uint8_t c, uint32_t spins);
/* Returns the byte (0..255), or -1 if nothing arrived within `spins` polls. */
int ev_uart_getc(uint32_t spins);
void ev_uart_write(const uint8_t *buf, uint32_t n);

#endif
