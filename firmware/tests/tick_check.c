/* Instruction counting check: a loop of exactly 3 instructions per iteration (nop, subs,
 * bne), timed with ev_board_ticks(); prints the ticks for N iterations (argv[1]). */
#include <stdio.h>
#include <stdlib.h>

#include "board.h"

int main(int argc, char **argv)
{
    uint32_t n = argc > 1 ? (uint32_t)strtoul(argv[1], NULL, 10) : 1000000u;
    uint64_t t0, t1;
    ev_board_init();
    t0 = ev_board_ticks();
    __asm__ volatile("1: nop\n\tsubs %0, %0, #1\n\tbne 1b" : "+r"(n));
    t1 = ev_board_ticks();
    printf("ticks %lu %lu\n", (unsigned long)((t1 - t0) >> 32), (unsigned long)((t1 - t0) & 0xFFFFFFFFu));
    return 0;
}
