/* add/sub (TFLite int8 ADD: both operands rescaled to a common 2^left_shift grid) and mul,
 * with numpy broadcasting through per-operand strides (0 on broadcast axes). The innermost
 * axis runs as a plain strided loop; an odometer advances the outer axes once per row. */
#include "edgevio_kernels.h"

/* Offsets of a and b at the start of row `row` (outer axes only). */
static void ev_bcast_row(const ev_bcast *bc, int32_t row, int32_t *oa, int32_t *ob)
{
    int32_t d;
    *oa = 0;
    *ob = 0;
    for (d = bc->rank - 2; d >= 0; --d) {
        const int32_t i = row % bc->shape[d];
        row /= bc->shape[d];
        *oa += i * bc->a_strides[d];
        *ob += i * bc->b_strides[d];
    }
}

static int8_t ev_add_one(const ev_add_params *p, int32_t a, int32_t b)
{
    const int32_t sa = ev_requant(EV_LSHIFT(a - p->a_zp, p->left_shift), p->a_mult, p->a_shift, p->rounding);
    const int32_t sb = ev_requant(EV_LSHIFT(b - p->b_zp, p->left_shift), p->b_mult, p->b_shift, p->rounding);
    const int64_t raw = p->subtract ? (int64_t)sa - sb : (int64_t)sa + sb;
    return ev_clamp8(ev_requant(raw, p->y_mult, p->y_shift, p->rounding) + p->y_zp, p->act_min, p->act_max);
}

void ev_add(const ev_add_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    const ev_bcast *bc = &p->bc;
    const int32_t inner = bc->rank > 0 ? bc->shape[bc->rank - 1] : 1;
    const int32_t sa = bc->rank > 0 ? bc->a_strides[bc->rank - 1] : 0;
    const int32_t sb = bc->rank > 0 ? bc->b_strides[bc->rank - 1] : 0;
    const int32_t rows = bc->count / inner;
    int32_t row, j;
    for (row = 0; row < rows; ++row) {
        int32_t oa, ob;
        int8_t *yr = y + row * inner;
        ev_bcast_row(bc, row, &oa, &ob);
        for (j = 0; j < inner; ++j) {
            yr[j] = ev_add_one(p, a[oa + j * sa], b[ob + j * sb]);
        }
    }
}

void ev_mul(const ev_mul_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    const ev_bcast *bc = &p->bc;
    const int32_t inner = bc->rank > 0 ? bc->shape[bc->rank - 1] : 1;
    const int32_t sa = bc->rank > 0 ? bc->a_strides[bc->rank - 1] : 0;
    const int32_t sb = bc->rank > 0 ? bc->b_strides[bc->rank - 1] : 0;
    const int32_t rows = bc->count / inner;
    int32_t row, j;
    for (row = 0; row < rows; ++row) {
        int32_t oa, ob;
        int8_t *yr = y + row * inner;
        ev_bcast_row(bc, row, &oa, &ob);
        for (j = 0; j < inner; ++j) {
            const int32_t prod = ((int32_t)a[oa + j * sa] - p->a_zp) * ((int32_t)b[ob + j * sb] - p->b_zp);
            yr[j] = ev_clamp8(ev_requant(EV_LSHIFT(prod, p->left_shift), p->y_mult, p->y_shift, p->rounding) + p->y_zp,
                              p->act_min, p->act_max);
        }
    }
}
