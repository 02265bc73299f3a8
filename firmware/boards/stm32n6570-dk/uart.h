/* USART1 of the STM32N6 (ST-LINK virtual COM port on the STM32N6570-DK): polled, bounded. */
#ifndef EDGEVIO_UART_H
#define EDGEVIO_UART_H

#include <stdint.h>

void ev_uart_init(void);
int ev_uart_putc(uint8_t c, uint32_t spins);
int ev_uart_getc(uint32_t spins);
void ev_uart_write(const uint8_t *buf, uint32_t n);

#endif
