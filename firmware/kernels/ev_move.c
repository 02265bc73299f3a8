/* Pure data movement: reshape (copy), transpose/slice (strided gather), pad (fill + scatter). */
#include "edgevio_kernels.h"

void ev_copy_nd(const ev_copy_params *p, const int8_t *x, int8_t *y)
{
    int32_t idx[EV_MAX_DIMS] = {0};
    int32_t i, d, os = p->src_base, od = p->dst_base;
    for (i = 0; i < p->count; ++i) {
        y[od] = x[os];
        for (d = p->rank - 1; d >= 0; --d) {
            os += p->src_strides[d];
            od += p->dst_strides[d];
            if (++idx[d] < p->shape[d]) {
                break;
            }
            os -= p->src_strides[d] * p->shape[d];
            od -= p->dst_strides[d] * p->shape[d];
            idx[d] = 0;
        }
    }
}

void ev_fill(int32_t count, int8_t value, int8_t *y)
{
    int32_t i;
    for (i = 0; i < count; ++i) {
        y[i] = value;
    }
}

void ev_copy(int32_t count, const int8_t *x, int8_t *y)
{
    int32_t i;
    for (i = 0; i < count; ++i) {
        y[i] = x[i];
    }
}
