/* gemm: conv (k x k, 1x1, grouped) and fully connected layers as one int8 dot-product core.
 *
 * The generator folds the input zero point into the bias at compile time,
 * bias'[co] = bias[co] - x_zp * sum(w[co]), so every output is bias' + sum x * w over raw
 * int8 values: padded taps must then hold x_zp (they add x_zp * w, which bias' removes).
 * |bias'| + sum |w| * max|x| < 2^31 is proved per step (edgevio/codegen/safety.py), so no
 * partial sum in any order leaves int32 and the result is the reference's integer.
 *
 * conv: activations stay NCHW in the caller's buffers; the channels-last layout lives in
 * scratch only. For each group the kernel copies its input channels into a padded
 * channels-last plane, plane[i][j][ci] = x[g*cg + ci][i - pad_t][j - pad_l] (x_zp outside
 * the input), i < strip_h, j < strip_w. The generator stores the weights as
 * (Co, kh, kw, C/groups) (OHWI), so a position's im2col row (ky, kx, ci) is a list of
 * runs in the plane: one of kw * cg bytes per kernel row (dil_w = 1; else kw runs of cg).
 * With one run (1-D and pointwise convs) the plane row is read in place; with several the
 * kernel gathers one output row's im2col rows (w_out x K bytes, vector copies of the runs)
 * after the plane. Then each position's row is K contiguous bytes, and Helium computes
 * four positions of one channel per pass: VMLADAVA sums 16 int8 products per instruction,
 * the weight vector shared by the four rows, tails predicated by the loop (WLSTP/LETP);
 * the four sums are four consecutive NCHW output bytes, requantized in one int32x4.
 * fc is the same dot product with x's rows already contiguous (ev_fc.c, ev_fc_gemm). */
#include "edgevio_kernels.h"

#include "edgevio_mve.h"

#ifdef EV_HAVE_MVE
#define EV_FILL ev_fill_mve
#define EV_COPY ev_copy_mve
#else
#define EV_FILL ev_fill
#define EV_COPY ev_copy
#endif

static int8_t ev_gemm_out(int32_t acc, int32_t m, int32_t s, int32_t y_zp, int32_t lo, int32_t hi, int rounding)
{
    return ev_clamp8(ev_add_zp(ev_requant(acc, m, s, rounding), y_zp), lo, hi);
}

/* The padded channels-last plane of group g (layout above). */
static void ev_gemm_plane(const ev_conv_params *p, const int8_t *x, int32_t g, int8_t *plane)
{
    const int32_t cg = p->c_in / p->groups;
    const int32_t sw = p->strip_w;
    const int32_t hw_in = p->h_in * p->w_in;
    const int8_t zp = (int8_t)p->x_zp;
    /* plane columns [jlo, jhi) come from the input, the rest are padding */
    const int32_t jlo = p->pad_l < sw ? p->pad_l : sw;
    const int32_t jhi = p->pad_l + p->w_in < sw ? p->pad_l + p->w_in : sw;
    int32_t i, ci;
    for (i = 0; i < p->strip_h; ++i) {
        const int32_t ih = i - p->pad_t;
        int8_t *row = plane + i * sw * cg;
        if (ih < 0 || ih >= p->h_in) {
            EV_FILL(sw * cg, zp, row);
            continue;
        }
        EV_FILL(jlo * cg, zp, row);
        EV_FILL((sw - jhi) * cg, zp, row + jhi * cg);
        for (ci = 0; ci < cg; ++ci) {
            /* src[t] is plane column jlo + t */
            const int8_t *src = x + (g * cg + ci) * hw_in + ih * p->w_in + (jlo - p->pad_l);
            int8_t *dst = row + jlo * cg + ci;
            const int32_t n = jhi - jlo;
            int32_t t = 0;
#ifdef EV_HAVE_MVE
            if (cg <= 8191) { /* 16-bit lane offsets up to 7 * cg */
                /* eight columns per step: widening load, byte scatter at a stride of cg */
                const uint16x8_t offs = vmulq_n_u16(vidupq_n_u16(0, 1), (uint16_t)cg);
                for (; t + 8 <= n; t += 8) {
                    vstrbq_scatter_offset_s16(dst + t * cg, offs, vldrbq_s16(src + t));
                }
            }
#endif
            for (; t < n; ++t) {
                dst[t * cg] = src[t];
            }
        }
    }
}

/* The im2col rows of output row oh's positions from the plane: rows[ow][ky][kx][ci]. */
static void ev_gemm_im2col_row(const ev_conv_params *p, const int8_t *plane, int32_t oh, int8_t *rows)
{
    const int32_t cg = p->c_in / p->groups;
    const int32_t row_bytes = p->strip_w * cg;
    const int32_t run = p->dil_w == 1 ? p->kw * cg : cg;
    const int32_t runs_per_row = p->dil_w == 1 ? 1 : p->kw;
    const int8_t *src = plane + oh * p->stride_h * row_bytes;
    int32_t ow, ky, r;
    for (ow = 0; ow < p->w_out; ++ow, src += p->stride_w * cg) {
        for (ky = 0; ky < p->kh; ++ky) {
            for (r = 0; r < runs_per_row; ++r, rows += run) {
                EV_COPY(run, src + ky * p->dil_h * row_bytes + r * p->dil_w * cg, rows);
            }
        }
    }
}

#ifdef EV_HAVE_MVE
/* a0..a3 += dot(w[0..k), xi[0..k)) for the four rows x0..x3 (k > 0), 16 int8 lanes per
 * VMLADAVA, the weight vector shared by the four rows. A tail-predicated low-overhead
 * loop (WLSTP/LETP: the last pass masks the lanes past k, which load nothing and add
 * nothing) in inline assembly: VMLADAVA accumulates only into even core registers
 * ("Te"), and compiled from intrinsics the loop ran out of them and spilled the row
 * pointers (about 2x the instructions). The pointers advance; callers discard them. */
#define EV_DOT4_MVE(x0, x1, x2, x3, w, k, a0, a1, a2, a3)                                                      \
    __asm__ volatile("   wlstp.8     lr, %[cnt], 1f\n"                                                         \
                     "2: vldrb.8     q0, [%[wp]], #16\n"                                                       \
                     "   vldrb.8     q1, [%[r0]], #16\n"                                                       \
                     "   vmladava.s8 %[o0], q0, q1\n"                                                          \
                     "   vldrb.8     q2, [%[r1]], #16\n"                                                       \
                     "   vmladava.s8 %[o1], q0, q2\n"                                                          \
                     "   vldrb.8     q3, [%[r2]], #16\n"                                                       \
                     "   vmladava.s8 %[o2], q0, q3\n"                                                          \
                     "   vldrb.8     q1, [%[r3]], #16\n"                                                       \
                     "   vmladava.s8 %[o3], q0, q1\n"                                                          \
                     "   letp        lr, 2b\n"                                                                 \
                     "1:\n"                                                                                    \
                     : [wp] "+r"(w), [r0] "+r"(x0), [r1] "+r"(x1), [r2] "+r"(x2), [r3] "+r"(x3), [o0] "+Te"(a0), \
                       [o1] "+Te"(a1), [o2] "+Te"(a2), [o3] "+Te"(a3)                                            \
                     : [cnt] "r"(k)                                                                             \
                     : "q0", "q1", "q2", "q3", "memory", "r14")


/* n_quads x 4 consecutive outputs of one channel from rows x + q*step (q < 4 per quad),
 * double rounding, to y. The requantization constants are copied into a local first: the
 * dot product's asm clobbers memory, which would reload them from *rq on every quad. */
static __attribute__((noinline)) void ev_gemm_quads_mve(const int8_t *x, int32_t step, const int8_t *w, int32_t k,
                                                        int32_t b, int32_t n_quads, const ev_requant_n *rq, int8_t *y)
{
    const ev_requant_n r = *rq;
    for (; n_quads > 0; --n_quads, x += 4 * step, y += 4) {
        const int8_t *x0 = x, *x1 = x + step, *x2 = x1 + step, *x3 = x2 + step, *wr = w;
        int32_t a0 = b, a1 = b, a2 = b, a3 = b;
        int32x4_t v;
        EV_DOT4_MVE(x0, x1, x2, x3, wr, k, a0, a1, a2, a3);
        v = vdupq_n_s32(a0);
        v = vsetq_lane_s32(a1, v, 1);
        v = vsetq_lane_s32(a2, v, 2);
        v = vsetq_lane_s32(a3, v, 3);
        vstrbq_s32(y, ev_out_double_n(v, &r));
    }
}

/* acc[q] = b + dot(w, x + q*step) for q < nq (1..4), predicated 16-lane passes; the
 * missing positions re-read the last one (computed, never stored). */
static void ev_gemm_few_mve(const int8_t *x, int32_t step, int32_t nq, const int8_t *w, int32_t k, int32_t b,
                            int32_t acc[4])
{
    const int8_t *x0 = x, *x1 = x + (nq > 1 ? step : 0), *x2 = x + (nq > 2 ? 2 * step : 0);
    const int8_t *x3 = x + (nq > 3 ? 3 * step : 0);
    int32_t a0 = b, a1 = b, a2 = b, a3 = b;
    EV_DOT4_MVE(x0, x1, x2, x3, w, k, a0, a1, a2, a3);
    acc[0] = a0;
    acc[1] = a1;
    acc[2] = a2;
    acc[3] = a3;
}
#endif

/* One output row of channels [co0, co1) from im2col rows x + ow*step (k bytes each);
 * y_row = y + oh*w_out. Channels outermost, so a channel's weights, bias and
 * requantization constants stay put while four positions at a time slide along. */
static void ev_gemm_conv_row(const ev_conv_params *p, const int8_t *x, int32_t step, int32_t k, const int8_t *w,
                             const int32_t *bias, const int32_t *mult, const int32_t *shift, int32_t co0, int32_t co1,
                             int8_t *y_row)
{
    const int32_t hw_out = p->h_out * p->w_out, w_out = p->w_out;
    const int32_t y_zp = p->y_zp, lo = p->act_min, hi = p->act_max, rounding = p->rounding;
    int32_t co, ow, i;
    for (co = co0; co < co1; ++co) {
        const int8_t *wc = w + co * k;
        const int32_t b = bias[co], m = mult[co], s = shift[co];
        int8_t *yc = y_row + co * hw_out;
#ifdef EV_HAVE_MVE
        int32_t acc[4];
        if (rounding == EV_ROUND_DOUBLE) {
            const ev_requant_n rq = ev_requant_n_init(m, s, y_zp, lo, hi);
            ev_gemm_quads_mve(x, step, wc, k, b, w_out >> 2, &rq, yc);
            if ((w_out & 3) && w_out >= 4) {
                /* the last four positions again: the overlap rewrites the same bytes */
                ev_gemm_quads_mve(x + (w_out - 4) * step, step, wc, k, b, 1, &rq, yc + w_out - 4);
            } else if (w_out & 3) {
                ev_gemm_few_mve(x, step, w_out, wc, k, b, acc);
                vstrbq_p_s32(yc, ev_out_double_n(vld1q_s32(acc), &rq), vctp32q((uint32_t)w_out));
            }
            continue;
        }
        for (ow = 0; ow < w_out; ow += 4) {
            const int32_t nq = w_out - ow < 4 ? w_out - ow : 4;
            ev_gemm_few_mve(x + ow * step, step, nq, wc, k, b, acc);
            for (i = 0; i < nq; ++i) {
                yc[ow + i] = ev_gemm_out(acc[i], m, s, y_zp, lo, hi, rounding);
            }
        }
#else
        for (ow = 0; ow < w_out; ++ow) {
            const int8_t *xr = x + ow * step;
            int32_t a = b;
            for (i = 0; i < k; ++i) {
                a += (int32_t)xr[i] * wc[i];
            }
            yc[ow] = ev_gemm_out(a, m, s, y_zp, lo, hi, rounding);
        }
#endif
    }
}

void ev_conv_gemm(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
                  const int32_t *mult, const int32_t *shift, int8_t *scratch, int8_t *y)
{
    const int32_t cg = p->c_in / p->groups;
    const int32_t cog = p->c_out / p->groups;
    const int32_t k = cg * p->kh * p->kw;
    const int32_t row_bytes = p->strip_w * cg;
    /* several runs per position: im2col rows after the plane (16-byte aligned) */
    const int32_t one_run = p->kh == 1 && (p->dil_w == 1 || p->kw == 1);
    int8_t *rows = scratch + ((p->strip_h * row_bytes + 15) & ~15);
    int32_t gi, oh;
    for (gi = 0; gi < p->groups; ++gi) {
        ev_gemm_plane(p, x, gi, scratch);
        for (oh = 0; oh < p->h_out; ++oh) {
            if (one_run) {
                ev_gemm_conv_row(p, scratch + oh * p->stride_h * row_bytes, p->stride_w * cg, k, w, bias, mult,
                                 shift, gi * cog, (gi + 1) * cog, y + oh * p->w_out);
            } else {
                ev_gemm_im2col_row(p, scratch, oh, rows);
                ev_gemm_conv_row(p, rows, k, k, w, bias, mult, shift, gi * cog, (gi + 1) * cog, y + oh * p->w_out);
            }
        }
    }
}
