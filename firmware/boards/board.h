/* Board interface the harness and tests use; one implementation per board directory. */
#ifndef EDGEVIO_BOARD_H
#define EDGEVIO_BOARD_H

#include <stdint.h>

/* Called first by main(); sets up clocks/timers the board needs. */
void ev_board_init(void);

/* Monotonic tick counter (wraps are folded in). Host: clock() ticks; an547 under
 * `-icount shift=0`: SysTick ticks of the 32 MHz system clock (31.25 instructions each). */
uint64_t ev_board_ticks(void);

/* Ticks per second of ev_board_ticks(), for reports. */
uint32_t ev_board_tick_hz(void);

#endif
