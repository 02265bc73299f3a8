/* UART0 round trip for tests/test_firmware_board.py: sends "READY\n", then answers each
 * received byte b with (b + 1) mod 256 until 256 bytes have been echoed or the line is
 * idle for a bounded time. Returns the number of bytes echoed (QEMU's exit status). */
#include "board.h"
#include "uart.h"

int main(int argc, char **argv)
{
    static const uint8_t ready[] = "READY\n";
    int n = 0;
    (void)argc;
    (void)argv;
    ev_board_init();
    ev_uart_init();
    ev_uart_write(ready, sizeof(ready) - 1u);
    while (n < 256) {
        const int c = ev_uart_getc(50000000u);
        if (c < 0) {
            break;
        }
        if (ev_uart_putc((uint8_t)((c + 1) & 0xFF), 1000000u) != 0) {
            break;
        }
        ++n;
    }
    return n == 256 ? 0 : 1;
}
