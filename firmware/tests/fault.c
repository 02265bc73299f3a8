/* Fault and hang behaviour of the an547 board: "fault" reads an unmapped address (BusFault,
 * escalated to HardFault) and must make QEMU exit with status 99; "hang" spins forever so the
 * runner's timeout and kill-by-PID can be checked. */
#include <stdio.h>
#include <string.h>

#include "board.h"

int main(int argc, char **argv)
{
    ev_board_init();
    if (argc > 1 && strcmp(argv[1], "fault") == 0) {
        volatile uint32_t *bad = (volatile uint32_t *)0xF0000000u;
        printf("before fault\n");
        fflush(stdout);
        return (int)*bad;
    }
    if (argc > 1 && strcmp(argv[1], "hang") == 0) {
        for (;;) {
            __asm__ volatile("nop");
        }
    }
    return 0;
}
