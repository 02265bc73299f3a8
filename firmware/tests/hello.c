/* Smallest board check: prints through semihosting, echoes its argv, returns argc. */
#include <stdio.h>

#include "board.h"

int main(int argc, char **argv)
{
    int i;
    ev_board_init();
    printf("hello from edgevio\n");
    for (i = 0; i < argc; ++i) {
        printf("arg %d %s\n", i, argv[i]);
    }
    return argc;
}
