/* int16-output steps (quantize --output-bits 16): the graph output head only, so plain
 * scalar loops on every target (Helium builds included). Inputs are int8 (concat and the
 * copy also int16). An int16 value is stored as its two little-endian bytes through
 * memcpy: the tensors live in int8_t byte buffers (arena, caller-owned I/O), so no pointer
 * is ever cast to int16_t, whatever its alignment. Semantics: edgevio/lower/program.py;
 * every int32 intermediate is bounded at compile time (edgevio/codegen/safety.py). */
#include <string.h>

#include "edgevio_kernels.h"

static void ev_store16(int8_t *y, int32_t i, int32_t v)
{
    const int16_t h = (int16_t)v;
    memcpy(y + 2 * i, &h, sizeof h);
}

static int32_t ev_load16(const int8_t *x, int32_t i)
{
    int16_t h;
    memcpy(&h, x + 2 * i, sizeof h);
    return h;
}

static int32_t ev_out16(int64_t acc, int32_t m, int32_t s, int32_t rounding, int32_t y_zp, int32_t lo, int32_t hi)
{
    const int32_t v = ev_add_zp(ev_requant(acc, m, s, rounding), y_zp);
    return v > hi ? hi : (v < lo ? lo : v);
}

void ev_fc_s16(const ev_fc_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
               const int32_t *mult, const int32_t *shift, int8_t *y)
{
    int32_t r, n, k;
    for (r = 0; r < p->rows; ++r) {
        const int8_t *xr = x + r * p->k;
        for (n = 0; n < p->n; ++n) {
            const int8_t *wn = w + n * p->k;
            int32_t acc = bias ? bias[n] : 0;
            for (k = 0; k < p->k; ++k) {
                acc += ((int32_t)xr[k] - p->x_zp) * wn[k];
            }
            ev_store16(y, r * p->n + n, ev_out16(acc, mult[n], shift[n], p->rounding, p->y_zp, p->act_min, p->act_max));
        }
    }
}

void ev_conv_s16(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
                 const int32_t *mult, const int32_t *shift, int8_t *y)
{
    const int32_t cg = p->c_in / p->groups, og = p->c_out / p->groups;
    int32_t co, oh, ow, ci, i, j;
    for (co = 0; co < p->c_out; ++co) {
        const int32_t c0 = (co / og) * cg;
        for (oh = 0; oh < p->h_out; ++oh) {
            for (ow = 0; ow < p->w_out; ++ow) {
                int32_t acc = bias ? bias[co] : 0;
                for (ci = 0; ci < cg; ++ci) {
                    const int8_t *xc = x + (c0 + ci) * p->h_in * p->w_in;
                    const int8_t *wc = w + ((co * cg + ci) * p->kh) * p->kw;
                    for (i = 0; i < p->kh; ++i) {
                        const int32_t ih = oh * p->stride_h - p->pad_t + i * p->dil_h;
                        if (ih < 0 || ih >= p->h_in) {
                            continue; /* a padded tap holds x_zp: it adds 0 */
                        }
                        for (j = 0; j < p->kw; ++j) {
                            const int32_t iw = ow * p->stride_w - p->pad_l + j * p->dil_w;
                            if (iw >= 0 && iw < p->w_in) {
                                acc += ((int32_t)xc[ih * p->w_in + iw] - p->x_zp) * wc[i * p->kw + j];
                            }
                        }
                    }
                }
                ev_store16(y, (co * p->h_out + oh) * p->w_out + ow,
                           ev_out16(acc, mult[co], shift[co], p->rounding, p->y_zp, p->act_min, p->act_max));
            }
        }
    }
}

/* Element e of y (row-major over bc->shape) reads a[sum idx * a_strides], b likewise. */
static void ev_bcast_next(const ev_bcast *bc, int32_t *idx, int32_t *oa, int32_t *ob)
{
    int32_t d;
    for (d = bc->rank - 1; d >= 0; --d) {
        *oa += bc->a_strides[d];
        *ob += bc->b_strides[d];
        if (++idx[d] < bc->shape[d]) {
            return;
        }
        *oa -= bc->a_strides[d] * bc->shape[d];
        *ob -= bc->b_strides[d] * bc->shape[d];
        idx[d] = 0;
    }
}

void ev_add_s16(const ev_add_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    int32_t idx[EV_MAX_DIMS] = {0};
    int32_t e, oa = 0, ob = 0;
    for (e = 0; e < p->bc.count; ++e) {
        const int32_t ra = ev_requant(EV_LSHIFT(a[oa] - p->a_zp, p->left_shift), p->a_mult, p->a_shift, p->rounding);
        const int32_t rb = ev_requant(EV_LSHIFT(b[ob] - p->b_zp, p->left_shift), p->b_mult, p->b_shift, p->rounding);
        const int64_t raw = p->subtract ? (int64_t)ra - rb : (int64_t)ra + rb;
        ev_store16(y, e, ev_out16(raw, p->y_mult, p->y_shift, p->rounding, p->y_zp, p->act_min, p->act_max));
        ev_bcast_next(&p->bc, idx, &oa, &ob);
    }
}

void ev_mul_s16(const ev_mul_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    int32_t idx[EV_MAX_DIMS] = {0};
    int32_t e, oa = 0, ob = 0;
    for (e = 0; e < p->bc.count; ++e) {
        const int32_t prod = ((int32_t)a[oa] - p->a_zp) * ((int32_t)b[ob] - p->b_zp);
        ev_store16(y, e, ev_out16(EV_LSHIFT(prod, p->left_shift), p->y_mult, p->y_shift, p->rounding, p->y_zp,
                                  p->act_min, p->act_max));
        ev_bcast_next(&p->bc, idx, &oa, &ob);
    }
}

/* y (int16) viewed as (outer, sum of inner_i); an input is int16 where its `wide` flag is set. */
void ev_concat_s16(const ev_concat_params *p, const int8_t *const *xs, int8_t *y)
{
    int32_t o, k, j, at = 0;
    for (o = 0; o < p->outer; ++o) {
        for (k = 0; k < p->n_inputs; ++k) {
            const ev_concat_input *q = &p->in[k];
            const int8_t *src = xs[k];
            const int32_t base = o * q->inner;
            for (j = 0; j < q->inner; ++j) {
                const int32_t v = q->wide ? ev_load16(src, base + j) : (int32_t)src[base + j];
                if (q->identity) {
                    ev_store16(y, at + j, v);
                } else {
                    const int32_t r = ev_add_zp(ev_requant(EV_LSHIFT(v - q->zp, p->left_shift), q->mult, q->shift, p->rounding),
                                                p->y_zp);
                    ev_store16(y, at + j, r > 32767 ? 32767 : (r < -32768 ? -32768 : r));
                }
            }
            at += q->inner;
        }
    }
}
