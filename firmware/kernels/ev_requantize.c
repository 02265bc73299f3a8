/* requantize and concat: move int8 values to another (scale, zero point) grid. */
#include "edgevio_kernels.h"

void ev_requantize(const ev_requantize_params *p, const int8_t *x, int8_t *y)
{
    int32_t i;
    for (i = 0; i < p->count; ++i) {
        y[i] = ev_sat8(ev_requant(EV_LSHIFT((int32_t)x[i] - p->x_zp, p->left_shift), p->mult, p->shift, p->rounding) + p->y_zp);
    }
}

/* y viewed as (outer, sum of inner_i): each input contributes `inner` contiguous values per row. */
void ev_concat(const ev_concat_params *p, const int8_t *const *xs, int8_t *y)
{
    int32_t o, k, j;
    for (o = 0; o < p->outer; ++o) {
        for (k = 0; k < p->n_inputs; ++k) {
            const ev_concat_input *q = &p->in[k];
            const int8_t *src = xs[k] + o * q->inner;
            if (q->identity) {
                for (j = 0; j < q->inner; ++j) {
                    y[j] = src[j];
                }
            } else {
                for (j = 0; j < q->inner; ++j) {
                    y[j] = ev_sat8(ev_requant(EV_LSHIFT((int32_t)src[j] - q->zp, p->left_shift), q->mult, q->shift, p->rounding) + p->y_zp);
                }
            }
            y += q->inner;
        }
    }
}
