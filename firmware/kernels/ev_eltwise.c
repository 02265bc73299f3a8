/* add/sub (TFLite int8 ADD: both operands rescaled to a common 2^left_shift grid) and mul,
 * with numpy broadcasting through per-operand strides (0 on broadcast axes). The innermost
 * axis is one row call (strided scalar loop, or Helium lanes); an odometer advances the
 * outer axes once per row. */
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
static void ev_add_row_mve(const void *pv, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb,
                           int8_t *y, int32_t n)
{
    const ev_add_params *p = (const ev_add_params *)pv;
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

static void ev_mul_row_mve(const void *pv, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb,
                           int8_t *y, int32_t n)
{
    const ev_mul_params *p = (const ev_mul_params *)pv;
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

/* One row of y: n outputs from a and b read with element strides sa and sb. */
typedef void (*ev_row_fn)(const void *p, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb, int8_t *y, int32_t n);

/* Broadcasting driver shared by add/sub and mul: the innermost axis is one row call. The
 * Helium row is taken where it applies ("double" rounding, strides 0 or 1). */
static void ev_bcast_rows(const ev_bcast *bc, const void *p, const int8_t *a, const int8_t *b, int8_t *y,
                          ev_row_fn scalar_row, ev_row_fn vector_row)
{
    const int32_t inner = bc->rank > 0 ? bc->shape[bc->rank - 1] : 1;
    const int32_t sa = bc->rank > 0 ? bc->a_strides[bc->rank - 1] : 0;
    const int32_t sb = bc->rank > 0 ? bc->b_strides[bc->rank - 1] : 0;
    const int32_t rows = bc->count / inner;
    const ev_row_fn row_fn = vector_row && (sa == 0 || sa == 1) && (sb == 0 || sb == 1) ? vector_row : scalar_row;
    int32_t row;
    for (row = 0; row < rows; ++row) {
        int32_t oa, ob;
        ev_bcast_row(bc, row, &oa, &ob);
        row_fn(p, a + oa, sa, b + ob, sb, y + row * inner, inner);
    }
}

static void ev_add_row(const void *pv, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb, int8_t *y, int32_t n)
{
    const ev_add_params *p = (const ev_add_params *)pv;
    int32_t j;
    for (j = 0; j < n; ++j) {
        const int32_t ra = ev_requant(EV_LSHIFT(a[j * sa] - p->a_zp, p->left_shift), p->a_mult, p->a_shift, p->rounding);
        const int32_t rb = ev_requant(EV_LSHIFT(b[j * sb] - p->b_zp, p->left_shift), p->b_mult, p->b_shift, p->rounding);
        const int64_t raw = p->subtract ? (int64_t)ra - rb : (int64_t)ra + rb;
        y[j] = ev_clamp8(ev_requant(raw, p->y_mult, p->y_shift, p->rounding) + p->y_zp, p->act_min, p->act_max);
    }
}

static void ev_mul_row(const void *pv, const int8_t *a, int32_t sa, const int8_t *b, int32_t sb, int8_t *y, int32_t n)
{
    const ev_mul_params *p = (const ev_mul_params *)pv;
    int32_t j;
    for (j = 0; j < n; ++j) {
        const int32_t prod = ((int32_t)a[j * sa] - p->a_zp) * ((int32_t)b[j * sb] - p->b_zp);
        y[j] = ev_clamp8(ev_requant(EV_LSHIFT(prod, p->left_shift), p->y_mult, p->y_shift, p->rounding) + p->y_zp,
                         p->act_min, p->act_max);
    }
}

void ev_add(const ev_add_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    ev_row_fn vector_row = 0;
#ifdef EV_HAVE_MVE
    if (p->rounding == EV_ROUND_DOUBLE) {
        vector_row = ev_add_row_mve;
    }
#endif
    ev_bcast_rows(&p->bc, p, a, b, y, ev_add_row, vector_row);
}

void ev_mul(const ev_mul_params *p, const int8_t *a, const int8_t *b, int8_t *y)
{
    ev_row_fn vector_row = 0;
#ifdef EV_HAVE_MVE
    if (p->rounding == EV_ROUND_DOUBLE) {
        vector_row = ev_mul_row_mve;
    }
#endif
    ev_bcast_rows(&p->bc, p, a, b, y, ev_mul_row, vector_row);
}
