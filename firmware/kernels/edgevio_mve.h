/* Helium (MVE) forms of edgevio_arith.h's "double" rounding, for the vector kernel paths.
 * Bit-exact with the scalar ev_requant_double on int32 inputs, as CMSIS-NN's MVE kernels
 * are with its scalar ones:
 * - sat32(x << s) for s > 0 is VQSHL (saturating shift left);
 * - gemmlowp's SaturatingRoundingDoublingHighMul is VQRDMULH ((2ab + 2^31) >> 32 with
 *   saturation: the same rounding of ab / 2^31 for either sign, see the scalar comment);
 * - RoundingDivideByPOT(x, e) (half away from zero) is VRSHL by -e (half up) after adding
 *   -1 to negative x when e > 0 (CMSIS-NN's arm_divide_by_power_of_two_mve).
 * Single rounding needs 64-bit products per lane and stays scalar. */
#ifndef EDGEVIO_MVE_H
#define EDGEVIO_MVE_H

#if defined(__ARM_FEATURE_MVE) && (__ARM_FEATURE_MVE & 1)
#include <arm_mve.h>

#include "edgevio_arith.h"

#define EV_HAVE_MVE 1

/* ev_requant_double per lane, multipliers and shifts per lane. */
static inline int32x4_t ev_requant_double_mve(int32x4_t x, int32x4_t m, int32x4_t s)
{
    const int32x4_t zero = vdupq_n_s32(0);
    const int32x4_t left = vmaxq_s32(s, zero);
    const int32x4_t right = vminq_s32(s, zero); /* -e, e = max(-s, 0) */
    const int32x4_t v = vqrdmulhq_s32(vqshlq_s32(x, left), m);
    /* the sign bit of v & right is v's when e > 0 (right < 0), else 0: -1 for negative v */
    const int32x4_t fixup = vshrq_n_s32(vandq_s32(v, right), 31);
    return vrshlq_s32(vqaddq_s32(v, fixup), right);
}

/* clamp(requant(x) + y_zp, lo, hi) per lane, as the kernels' scalar ev_*_out helpers. */
static inline int32x4_t ev_out_double_mve(int32x4_t x, int32x4_t m, int32x4_t s, int32_t y_zp, int32_t lo, int32_t hi)
{
    const int32x4_t y = vqaddq_n_s32(ev_requant_double_mve(x, m, s), y_zp);
    return vminq_s32(vmaxq_s32(y, vdupq_n_s32(lo)), vdupq_n_s32(hi));
}

/* Per-channel requantization with one multiplier and shift for all four lanes (four
 * positions of one output channel, ev_gemm.c): the same operations as ev_out_double_mve
 * with the shifts and M as scalar registers (VQSHL/VRSHL Rm, VQRDMULH Rm), so a channel's
 * constants cost no vector registers. ev_requant_n_init once per channel, then
 * ev_out_double_n per four outputs. */
typedef struct {
    int32_t left, m, right; /* max(s, 0), M, -max(-s, 0) */
    int32x4_t neg_fix;      /* all ones where e = -right > 0: negative values get -1 first */
    int32x4_t lo, hi;
    int32_t y_zp;
} ev_requant_n;

static inline ev_requant_n ev_requant_n_init(int32_t m, int32_t s, int32_t y_zp, int32_t lo, int32_t hi)
{
    ev_requant_n r;
    r.left = s > 0 ? s : 0;
    r.m = m;
    r.right = s < 0 ? s : 0;
    r.neg_fix = vdupq_n_s32(s < 0 ? -1 : 0);
    r.lo = vdupq_n_s32(lo);
    r.hi = vdupq_n_s32(hi);
    r.y_zp = y_zp;
    return r;
}

/* clamp(requant(x) + y_zp, lo, hi) per lane with r's scalar-register constants. */
static inline int32x4_t ev_out_double_n(int32x4_t x, const ev_requant_n *r)
{
    const int32x4_t v = vqrdmulhq_n_s32(vqshlq_r_s32(x, r->left), r->m);
    const int32x4_t fixup = vandq_s32(vshrq_n_s32(v, 31), r->neg_fix);
    const int32x4_t y = vqaddq_n_s32(vrshlq_n_s32(vqaddq_s32(v, fixup), r->right), r->y_zp);
    return vminq_s32(vmaxq_s32(y, r->lo), r->hi);
}

/* Byte fill and copy, 16 lanes per step, the tail predicated (the conv kernels' padded
 * scratch planes; short runs, so inline rather than a call into ev_move.c). */
static inline void ev_fill_mve(int32_t count, int8_t value, int8_t *y)
{
    const int8x16_t v = vdupq_n_s8(value);
    int32_t i = 0;
    for (; i + 16 <= count; i += 16) {
        vst1q_s8(y + i, v);
    }
    if (i < count) {
        vstrbq_p_s8(y + i, v, vctp8q((uint32_t)(count - i)));
    }
}

/* count bytes from x to y (not overlapping, or equal): whole vectors unpredicated, then one
 * predicated tail (GCC moves a per-iteration predicate through a core register). */
static inline void ev_copy_mve(int32_t count, const int8_t *x, int8_t *y)
{
    int32_t i = 0;
    for (; i + 16 <= count; i += 16) {
        vst1q_s8(y + i, vld1q_s8(x + i));
    }
    if (i < count) {
        const mve_pred16_t p = vctp8q((uint32_t)(count - i));
        vstrbq_p_s8(y + i, vldrbq_z_s8(x + i, p), p);
    }
}

/* ---- One multiplier and shift for every lane (eltwise, requantize, concat, pools) ----
 * The same operations as ev_requant_double_mve with the multiplier and the left shift in
 * scalar registers (VQRDMULH Qd, Qn, Rm; VQSHL Qda, Rm). ev_rdhm_rshift_mve_n is the part
 * after the left shift: xl = sat32(x << max(s, 0)), `right` = min(s, 0) = -e in every lane
 * (so v & right has v's sign bit only when e > 0, and VRSHL by it is the right shift). */
static inline int32x4_t ev_rdhm_rshift_mve_n(int32x4_t xl, int32_t m, int32x4_t right)
{
    const int32x4_t v = vqrdmulhq_n_s32(xl, m);
    const int32x4_t fixup = vshrq_n_s32(vandq_s32(v, right), 31);
    return vrshlq_s32(vqaddq_s32(v, fixup), right);
}

/* ev_rdhm_rshift_mve_n where the right shift e = -right is known to be > 0: the fixup is
 * the sign (v >> 31) without the mask. */
static inline int32x4_t ev_rdhm_rshift_pos_mve_n(int32x4_t xl, int32_t m, int32x4_t right)
{
    const int32x4_t v = vqrdmulhq_n_s32(xl, m);
    return vrshlq_s32(vqaddq_s32(v, vshrq_n_s32(v, 31)), right);
}

#endif

#endif /* EDGEVIO_MVE_H */
