/* add/sub (TFLite int8 ADD: both operands rescaled to a common 2^left_shift grid) and mul,
 * with numpy broadcasting through per-operand strides (0 on broadcast axes). */
#include "edgevio_kernels.h"

/* Advance the broadcast odometer by one element of y; returns nothing, updates offsets. */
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

void ev_add(const ev_add_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    int32_t idx[EV_MAX_DIMS] = {0};
    int32_t i, oa = 0, ob = 0;
    for (i = 0; i < p->bc.count; ++i) {
        const int32_t sa = ev_requant(EV_LSHIFT((int32_t)a[oa] - p->a_zp, p->left_shift), p->a_mult, p->a_shift, p->rounding);
        const int32_t sb = ev_requant(EV_LSHIFT((int32_t)b[ob] - p->b_zp, p->left_shift), p->b_mult, p->b_shift, p->rounding);
        const int64_t raw = p->subtract ? (int64_t)sa - sb : (int64_t)sa + sb;
        y[i] = ev_clamp8(ev_requant(raw, p->y_mult, p->y_shift, p->rounding) + p->y_zp, p->act_min, p->act_max);
        ev_bcast_next(&p->bc, idx, &oa, &ob);
    }
}

void ev_mul(const ev_mul_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    int32_t idx[EV_MAX_DIMS] = {0};
    int32_t i, oa = 0, ob = 0;
    for (i = 0; i < p->bc.count; ++i) {
        const int32_t prod = ((int32_t)a[oa] - p->a_zp) * ((int32_t)b[ob] - p->b_zp);
        y[i] = ev_clamp8(ev_requant(EV_LSHIFT(prod, p->left_shift), p->y_mult, p->y_shift, p->rounding) + p->y_zp, p->act_min, p->act_max);
        ev_bcast_next(&p->bc, idx, &oa, &ob);
    }
}
