/* softmax along one axis with an exp table: p = round(e * 2^15 / S) in Q15, then requantized. */
#include "edgevio_kernels.h"

void ev_softmax(const ev_softmax_params *p, const int32_t *exp_table, const int8_t *x, int8_t *y)
{
    int32_t o, i, j;
    for (o = 0; o < p->outer; ++o) {
        for (i = 0; i < p->inner; ++i) {
            const int8_t *xs = x + o * p->axis_len * p->inner + i;
            int8_t *ys = y + o * p->axis_len * p->inner + i;
            int32_t mx = -128;
            int64_t s = 0;
            for (j = 0; j < p->axis_len; ++j) {
                if (xs[j * p->inner] > mx) {
                    mx = xs[j * p->inner];
                }
            }
            for (j = 0; j < p->axis_len; ++j) {
                s += exp_table[mx - xs[j * p->inner]];
            }
            if (s <= 0x7FFFFFFF) {
                /* e <= 2^16 (exp_table[0]) and s < 2^31: e * 2^15 + s / 2 < 2^32, so the
                 * division fits 32 unsigned bits, one hardware UDIV on the M55 instead of a
                 * library 64-bit division (~140 -> ~30 instructions an element). All terms
                 * are non-negative: C's truncating '/' is numpy's floor '//'. */
                const uint32_t s32 = (uint32_t)s, half = s32 / 2u;
                for (j = 0; j < p->axis_len; ++j) {
                    const uint32_t e = (uint32_t)exp_table[mx - xs[j * p->inner]];
                    const int32_t prob = (int32_t)((e * 32768u + half) / s32);
                    ys[j * p->inner] = ev_sat8(ev_requant(EV_LSHIFT(prob, p->left_shift), p->y_mult, p->y_shift, p->rounding) + p->y_zp);
                }
                continue;
            }
            for (j = 0; j < p->axis_len; ++j) {
                const int64_t e = exp_table[mx - xs[j * p->inner]];
                const int64_t prob = (e * 32768 + s / 2) / s;
                ys[j * p->inner] = ev_sat8(ev_requant(EV_LSHIFT(prob, p->left_shift), p->y_mult, p->y_shift, p->rounding) + p->y_zp);
            }
        }
    }
}
