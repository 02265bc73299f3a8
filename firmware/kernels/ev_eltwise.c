/* add/sub (TFLite int8 ADD: both operands rescaled to a common 2^left_shift grid) and mul,
 * with numpy broadcasting through per-operand strides (0 on broadcast axes). The innermost
 * axis runs as a plain strided loop; an odometer advances the outer axes once per row. */
#include "edgevio_kernels.h"
#include "edgevio_mve.h"

#ifdef EV_HAVE_MVE
/* Four int8 of a row as int32 lanes: contiguous (stride 1) or one broadcast value (stride 0). */
static int32x4_t ev_lanes(const int8_t *row, int32_t stride, int32_t j, mve_pred16_t pr)
{
    return stride ? vldrbq_z_s32(row + j, pr) : vdupq_n_s32(row[0]);
}

/* ev_add_one on four lanes, "double" rounding: every value fits int32 as in the scalar
 * form ((x - zp) << left_shift < 2^31 by the generator's proof), and sa +- sb saturates
 * where the scalar form's int64 sum is saturated by its requantization. */
static void ev_add_row_mve(const ev_add_params *p, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb,
                           int8_t *y, int32_t n)
{
    const int32x4_t ls = vdupq_n_s32(p->left_shift);
    const int32x4_t am = vdupq_n_s32(p->a_mult), as = vdupq_n_s32(p->a_shift);
    const int32x4_t bm = vdupq_n_s32(p->b_mult), bs = vdupq_n_s32(p->b_shift);
    const int32x4_t ym = vdupq_n_s32(p->y_mult), ys = vdupq_n_s32(p->y_shift);
    int32_t j;
    for (j = 0; j < n; j += 4) {
        const mve_pred16_t pr = vctp32q((uint32_t)(n - j));
        const int32x4_t xa = vshlq_s32(vsubq_n_s32(ev_lanes(a, sa, j, pr), p->a_zp), ls);
        const int32x4_t xb = vshlq_s32(vsubq_n_s32(ev_lanes(b, sb, j, pr), p->b_zp), ls);
        const int32x4_t ra = ev_requant_double_mve(xa, am, as);
        const int32x4_t rb = ev_requant_double_mve(xb, bm, bs);
        const int32x4_t raw = p->subtract ? vqsubq_s32(ra, rb) : vqaddq_s32(ra, rb);
        vstrbq_p_s32(y + j, ev_out_double_mve(raw, ym, ys, p->y_zp, p->act_min, p->act_max), pr);
    }
}

static void ev_mul_row_mve(const ev_mul_params *p, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb,
                           int8_t *y, int32_t n)
{
    const int32x4_t ls = vdupq_n_s32(p->left_shift);
    const int32x4_t ym = vdupq_n_s32(p->y_mult), ys = vdupq_n_s32(p->y_shift);
    int32_t j;
    for (j = 0; j < n; j += 4) {
        const mve_pred16_t pr = vctp32q((uint32_t)(n - j));
        const int32x4_t prod = vmulq_s32(vsubq_n_s32(ev_lanes(a, sa, j, pr), p->a_zp),
                                         vsubq_n_s32(ev_lanes(b, sb, j, pr), p->b_zp));
        vstrbq_p_s32(y + j, ev_out_double_mve(vshlq_s32(prod, ls), ym, ys, p->y_zp, p->act_min, p->act_max), pr);
    }
}
#endif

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
#ifdef EV_HAVE_MVE
        if (p->rounding == EV_ROUND_DOUBLE && (sa == 0 || sa == 1) && (sb == 0 || sb == 1)) {
            ev_add_row_mve(p, a + oa, sa, b + ob, sb, yr, inner);
            continue;
        }
#endif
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
#ifdef EV_HAVE_MVE
        if (p->rounding == EV_ROUND_DOUBLE && (sa == 0 || sa == 1) && (sb == 0 || sb == 1)) {
            ev_mul_row_mve(p, a + oa, sa, b + ob, sb, yr, inner);
            continue;
        }
#endif
        for (j = 0; j < inner; ++j) {
            const int32_t prod = ((int32_t)a[oa + j * sa] - p->a_zp) * ((int32_t)b[ob + j * sb] - p->b_zp);
            yr[j] = ev_clamp8(ev_requant(EV_LSHIFT(prod, p->left_shift), p->y_mult, p->y_shift, p->rounding) + p->y_zp,
                              p->act_min, p->act_max);
        }
    }
}
