/* lut: every elementwise function of one int8 input, as a 256-entry table indexed by x + 128. */
#include "edgevio_kernels.h"

void ev_lut(int32_t count, const int8_t *table, const int8_t *x, int8_t *y)
{
    int32_t i;
    for (i = 0; i < count; ++i) {
        y[i] = table[(int32_t)x[i] + 128];
    }
}
