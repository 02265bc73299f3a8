/* Host "board": the harness runs as an ordinary process; time comes from clock(). */
#include <time.h>

#include "board.h"

void ev_board_init(void)
{
}

uint64_t ev_board_ticks(void)
{
    return (uint64_t)clock();
}

uint32_t ev_board_tick_hz(void)
{
    return (uint32_t)CLOCKS_PER_SEC;
}
