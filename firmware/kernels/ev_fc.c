/* fc: y[r, n] = requant(bias[n] + sum_k (x[r, k] - x_zp) * w[n, k]), per-output-channel M/shift.
 * Four output channels share each loaded input value (fewer loads and loop overheads);
 * integer sums, so the grouping does not change the result. */
#include "edgevio_kernels.h"

static int8_t ev_fc_out(const ev_fc_params *p, int32_t acc, int32_t m, int32_t s)
{
    return ev_clamp8(ev_requant(acc, m, s, p->rounding) + p->y_zp, p->act_min, p->act_max);
}

void ev_fc(const ev_fc_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
           const int32_t *mult, const int32_t *shift, int8_t *y)
{
    const int32_t k_len = p->k;
    const int32_t x_zp = p->x_zp;
    int32_t r, n, k;
    for (r = 0; r < p->rows; ++r) {
        const int8_t *xr = x + r * k_len;
        int8_t *yr = y + r * p->n;
        for (n = 0; n + 4 <= p->n; n += 4) {
            const int8_t *w0 = w + n * k_len;
            const int8_t *w1 = w0 + k_len;
            const int8_t *w2 = w1 + k_len;
            const int8_t *w3 = w2 + k_len;
            int32_t a0 = bias ? bias[n] : 0, a1 = bias ? bias[n + 1] : 0;
            int32_t a2 = bias ? bias[n + 2] : 0, a3 = bias ? bias[n + 3] : 0;
            for (k = 0; k < k_len; ++k) {
                const int32_t xv = (int32_t)xr[k] - x_zp;
                a0 += xv * w0[k];
                a1 += xv * w1[k];
                a2 += xv * w2[k];
                a3 += xv * w3[k];
            }
            yr[n] = ev_fc_out(p, a0, mult[n], shift[n]);
            yr[n + 1] = ev_fc_out(p, a1, mult[n + 1], shift[n + 1]);
            yr[n + 2] = ev_fc_out(p, a2, mult[n + 2], shift[n + 2]);
            yr[n + 3] = ev_fc_out(p, a3, mult[n + 3], shift[n + 3]);
        }
        for (; n < p->n; ++n) {
            const int8_t *wn = w + n * k_len;
            int32_t acc = bias ? bias[n] : 0;
            for (k = 0; k < k_len; ++k) {
                acc += ((int32_t)xr[k] - x_zp) * (int32_t)wn[k];
            }
            yr[n] = ev_fc_out(p, acc, mult[n], shift[n]);
        }
    }
}
