/* fc: y[r, n] = requant(bias[n] + sum_k (x[r, k] - x_zp) * w[n, k]), per-output-channel M/shift. */
#include "edgevio_kernels.h"

void ev_fc(const ev_fc_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
           const int32_t *mult, const int32_t *shift, int8_t *y)
{
    int32_t r, n, k;
    for (r = 0; r < p->rows; ++r) {
        const int8_t *xr = x + r * p->k;
        for (n = 0; n < p->n; ++n) {
            const int8_t *wn = w + n * p->k;
            int32_t acc = bias ? bias[n] : 0;
            for (k = 0; k < p->k; ++k) {
                acc += ((int32_t)xr[k] - p->x_zp) * (int32_t)wn[k];
            }
            y[r * p->n + n] = ev_clamp8(ev_requant(acc, mult[n], shift[n], p->rounding) + p->y_zp, p->act_min, p->act_max);
        }
    }
}
