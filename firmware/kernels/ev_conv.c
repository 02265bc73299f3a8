/* conv: grouped/depthwise 2-D convolution (1-D as H = 1), per-channel requantization.
 * Padded taps hold x_zp, i.e. contribute 0, so each output position only visits the
 * kernel rows/columns that land inside the input (ranges computed once per position). */
#include "edgevio_kernels.h"

/* Number of taps t in [0, k) with 0 <= i0 + t*d < n: returns [lo, hi). */
static void ev_tap_range(int32_t i0, int32_t d, int32_t k, int32_t n, int32_t *lo, int32_t *hi)
{
    int32_t a = i0 >= 0 ? 0 : (-i0 + d - 1) / d;
    int32_t b = n - i0 <= 0 ? 0 : (n - i0 + d - 1) / d;
    *lo = a;
    *hi = b < k ? b : k;
}

void ev_conv(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
             const int32_t *mult, const int32_t *shift, int8_t *y)
{
    const int32_t cg = p->c_in / p->groups;
    const int32_t cog = p->c_out / p->groups;
    const int32_t hw_in = p->h_in * p->w_in;
    const int32_t ksz = p->kh * p->kw;
    const int32_t x_zp = p->x_zp;
    int32_t co, oh, ow, ci, ky, kx;
    for (co = 0; co < p->c_out; ++co) {
        const int8_t *xg = x + (co / cog) * cg * hw_in;
        const int8_t *wc = w + co * cg * ksz;
        const int32_t b = bias ? bias[co] : 0;
        int8_t *yc = y + co * p->h_out * p->w_out;
        for (oh = 0; oh < p->h_out; ++oh) {
            const int32_t ih0 = oh * p->stride_h - p->pad_t;
            int32_t ky_lo, ky_hi;
            ev_tap_range(ih0, p->dil_h, p->kh, p->h_in, &ky_lo, &ky_hi);
            for (ow = 0; ow < p->w_out; ++ow) {
                const int32_t iw0 = ow * p->stride_w - p->pad_l;
                int32_t kx_lo, kx_hi;
                int32_t acc = b;
                ev_tap_range(iw0, p->dil_w, p->kw, p->w_in, &kx_lo, &kx_hi);
                for (ci = 0; ci < cg; ++ci) {
                    const int8_t *wk = wc + ci * ksz;
                    for (ky = ky_lo; ky < ky_hi; ++ky) {
                        /* an integer row base may be negative (left padding); only in-range
                         * sums index x, so no out-of-bounds pointer is ever formed */
                        const int32_t row = (ci * p->h_in + ih0 + ky * p->dil_h) * p->w_in + iw0;
                        const int8_t *wr = wk + ky * p->kw;
                        for (kx = kx_lo; kx < kx_hi; ++kx) {
                            acc += ((int32_t)xg[row + kx * p->dil_w] - x_zp) * (int32_t)wr[kx];
                        }
                    }
                }
                yc[oh * p->w_out + ow] =
                    ev_clamp8(ev_requant(acc, mult[co], shift[co], p->rounding) + p->y_zp, p->act_min, p->act_max);
            }
        }
    }
}
