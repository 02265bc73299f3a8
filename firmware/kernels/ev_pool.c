/* maxpool and avgpool over (C, H, W). Padded taps: ignored by max (the reference pads with
 * -128, which never wins over a real tap and is the result of an all-padding window, as
 * here); zero for the average, counted only with count_include_pad. */
#include "edgevio_kernels.h"

void ev_maxpool(const ev_pool_geom *g, const int8_t *x, int8_t *y)
{
    int32_t c, oh, ow, ky, kx;
    for (c = 0; c < g->c; ++c) {
        const int8_t *xc = x + c * g->h_in * g->w_in;
        for (oh = 0; oh < g->h_out; ++oh) {
            for (ow = 0; ow < g->w_out; ++ow) {
                int32_t m = -128;
                for (ky = 0; ky < g->kh; ++ky) {
                    const int32_t ih = oh * g->stride_h - g->pad_t + ky * g->dil_h;
                    if (ih < 0 || ih >= g->h_in) {
                        continue;
                    }
                    for (kx = 0; kx < g->kw; ++kx) {
                        const int32_t iw = ow * g->stride_w - g->pad_l + kx * g->dil_w;
                        if (iw >= 0 && iw < g->w_in && xc[ih * g->w_in + iw] > m) {
                            m = xc[ih * g->w_in + iw];
                        }
                    }
                }
                y[(c * g->h_out + oh) * g->w_out + ow] = (int8_t)m;
            }
        }
    }
}

void ev_avgpool(const ev_avgpool_params *p, const int8_t *x, const int32_t *mult, const int32_t *shift, int8_t *y)
{
    const ev_pool_geom *g = &p->g;
    int32_t c, oh, ow, ky, kx;
    for (c = 0; c < g->c; ++c) {
        const int8_t *xc = x + c * g->h_in * g->w_in;
        for (oh = 0; oh < g->h_out; ++oh) {
            for (ow = 0; ow < g->w_out; ++ow) {
                int32_t sum = 0, n = 0;
                for (ky = 0; ky < g->kh; ++ky) {
                    const int32_t ih = oh * g->stride_h - g->pad_t + ky;
                    if (ih < 0 || ih >= g->h_in) {
                        continue;
                    }
                    for (kx = 0; kx < g->kw; ++kx) {
                        const int32_t iw = ow * g->stride_w - g->pad_l + kx;
                        if (iw >= 0 && iw < g->w_in) {
                            sum += (int32_t)xc[ih * g->w_in + iw] - p->x_zp;
                            ++n;
                        }
                    }
                }
                if (p->count_include_pad) {
                    n = g->kh * g->kw;
                }
                y[(c * g->h_out + oh) * g->w_out + ow] = ev_sat8(ev_requant(EV_LSHIFT(sum, p->left_shift), mult[n], shift[n], p->rounding) + p->y_zp);
            }
        }
    }
}
