/* conv: grouped/depthwise 2-D convolution (1-D as H = 1), per-channel requantization.
 * Padded taps hold x_zp, i.e. contribute 0, so they are skipped. */
#include "edgevio_kernels.h"

void ev_conv(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
             const int32_t *mult, const int32_t *shift, int8_t *y)
{
    const int32_t cg = p->c_in / p->groups;
    const int32_t cog = p->c_out / p->groups;
    int32_t co, oh, ow, ci, ky, kx;
    for (co = 0; co < p->c_out; ++co) {
        const int32_t g = co / cog;
        const int8_t *wc = w + (int32_t)co * cg * p->kh * p->kw;
        for (oh = 0; oh < p->h_out; ++oh) {
            const int32_t ih0 = oh * p->stride_h - p->pad_t;
            for (ow = 0; ow < p->w_out; ++ow) {
                const int32_t iw0 = ow * p->stride_w - p->pad_l;
                int32_t acc = bias ? bias[co] : 0;
                for (ci = 0; ci < cg; ++ci) {
                    const int8_t *xc = x + (g * cg + ci) * p->h_in * p->w_in;
                    const int8_t *wk = wc + ci * p->kh * p->kw;
                    for (ky = 0; ky < p->kh; ++ky) {
                        const int32_t ih = ih0 + ky * p->dil_h;
                        if (ih < 0 || ih >= p->h_in) {
                            continue;
                        }
                        for (kx = 0; kx < p->kw; ++kx) {
                            const int32_t iw = iw0 + kx * p->dil_w;
                            if (iw < 0 || iw >= p->w_in) {
                                continue;
                            }
                            acc += ((int32_t)xc[ih * p->w_in + iw] - p->x_zp) * (int32_t)wk[ky * p->kw + kx];
                        }
                    }
                }
                y[(co * p->h_out + oh) * p->w_out + ow] =
                    ev_clamp8(ev_requant(acc, mult[co], shift[co], p->rounding) + p->y_zp, p->act_min, p->act_max);
            }
        }
    }
}
