/* edgevio portable C99 kernels: one plain function per integer step op family, mirroring
 * edgevio/refint/kernels.py (semantics: edgevio/lower/program.py). Tensors are one sample,
 * contiguous, row-major in ONNX layout (NCHW). Parameters are precomputed by the code
 * generator into const structs, so kernels do no shape inference and no allocation.
 * Outputs may alias an input only where the generator's arena planner says so (elementwise
 * ops reading and writing the same index), hence no `restrict`.
 */
#ifndef EDGEVIO_KERNELS_H
#define EDGEVIO_KERNELS_H

#include <stdint.h>

#include "edgevio_arith.h"

#define EV_MAX_DIMS 8

/* v << left_shift for any sign (the generator proves |v| << left_shift < 2^31). */
#define EV_LSHIFT(v, ls) ((int64_t)(v) * ((int64_t)1 << (ls)))

/* Constant data in a named section so a linker script can put it in flash (QSPI on an547). */
#if defined(__GNUC__)
#define EV_WEIGHTS __attribute__((section(".edgevio_weights"), aligned(16)))
#define EV_ARENA __attribute__((section(".edgevio_arena"), aligned(16)))
#else
#define EV_WEIGHTS
#define EV_ARENA
#endif

typedef struct {
    int32_t c_in, h_in, w_in, c_out, h_out, w_out;
    int32_t kh, kw, stride_h, stride_w, pad_t, pad_l, dil_h, dil_w, groups;
    int32_t x_zp, y_zp, act_min, act_max, rounding;
    /* scratch geometry of ev_conv_gemm / ev_dwconv, set by the generator (0 for ev_conv):
     * strip_w = (w_out-1)*stride_w + (kw-1)*dil_w + 1 padded input columns, strip_h the same
     * in rows; scratch bytes strip_h*strip_w*(c_in/groups), plus w_out*K after it
     * 16-byte aligned when kh > 1 or (dil_w > 1 and kw > 1) (gemm) or strip_h*strip_w (dwconv) */
    int32_t strip_w, strip_h;
} ev_conv_params;

/* bias may be NULL (zero). Weight layout (Co, C/groups, kh, kw). */
void ev_conv(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
             const int32_t *mult, const int32_t *shift, int8_t *y);

/* Folded-bias forms (bias' = bias - x_zp * sum w, never NULL; the generator proves
 * |bias'| + sum |w| * max|x| < 2^31): one int8 dot-product core (ev_gemm.c) and a depthwise
 * kernel (ev_dwconv.c, groups == c_in, any channel multiplier). ev_conv_gemm takes weights
 * (Co, kh, kw, C/groups); ev_dwconv (Co, 1, kh, kw). scratch: see ev_conv_params. */
void ev_conv_gemm(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
                  const int32_t *mult, const int32_t *shift, int8_t *scratch, int8_t *y);
void ev_dwconv(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
               const int32_t *mult, const int32_t *shift, int8_t *scratch, int8_t *y);

typedef struct {
    int32_t rows, k, n, x_zp, y_zp, act_min, act_max, rounding;
} ev_fc_params;

void ev_fc(const ev_fc_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
           const int32_t *mult, const int32_t *shift, int8_t *y);
/* ev_fc with the folded bias (ev_fc.c). */
void ev_fc_gemm(const ev_fc_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
                const int32_t *mult, const int32_t *shift, int8_t *y);

/* Broadcasting: iterate y's shape; a/b strides are element strides, 0 on broadcast axes. */
typedef struct {
    int32_t rank, count;
    int32_t shape[EV_MAX_DIMS], a_strides[EV_MAX_DIMS], b_strides[EV_MAX_DIMS];
} ev_bcast;

typedef struct {
    ev_bcast bc;
    int32_t a_zp, b_zp, y_zp, left_shift, a_mult, a_shift, b_mult, b_shift, y_mult, y_shift;
    int32_t act_min, act_max, subtract, rounding;
} ev_add_params;

void ev_add(const ev_add_params *p, const int8_t *a, const int8_t *b, int8_t *y);

typedef struct {
    ev_bcast bc;
    int32_t a_zp, b_zp, y_zp, left_shift, y_mult, y_shift, act_min, act_max, rounding;
} ev_mul_params;

void ev_mul(const ev_mul_params *p, const int8_t *a, const int8_t *b, int8_t *y);

typedef struct {
    int32_t count, x_zp, y_zp, left_shift, mult, shift, rounding;
} ev_requantize_params;

void ev_requantize(const ev_requantize_params *p, const int8_t *x, int8_t *y);

typedef struct {
    int32_t inner, zp, mult, shift, identity, wide; /* wide: this input is int16 (ev_concat_s16) */
} ev_concat_input;

typedef struct {
    int32_t n_inputs, outer, y_zp, left_shift, rounding;
    const ev_concat_input *in;
} ev_concat_params;

void ev_concat(const ev_concat_params *p, const int8_t *const *xs, int8_t *y);

/* int16-output forms (ev_wide.c, scalar): y holds little-endian int16 values in int8_t
 * bytes (2 per element); act_min/act_max are int16's. ev_conv_s16 and ev_fc_s16 take the
 * unfolded bias (may be NULL) and ev_conv's weight layout. */
void ev_fc_s16(const ev_fc_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
               const int32_t *mult, const int32_t *shift, int8_t *y);
void ev_conv_s16(const ev_conv_params *p, const int8_t *x, const int8_t *w, const int32_t *bias,
                 const int32_t *mult, const int32_t *shift, int8_t *y);
void ev_add_s16(const ev_add_params *p, const int8_t *a, const int8_t *b, int8_t *y);
void ev_mul_s16(const ev_mul_params *p, const int8_t *a, const int8_t *b, int8_t *y);
void ev_concat_s16(const ev_concat_params *p, const int8_t *const *xs, int8_t *y);

void ev_lut(int32_t count, const int8_t *table, const int8_t *x, int8_t *y);

typedef struct {
    int32_t c, h_in, w_in, h_out, w_out, kh, kw, stride_h, stride_w, pad_t, pad_l, dil_h, dil_w;
} ev_pool_geom;

void ev_maxpool(const ev_pool_geom *g, const int8_t *x, int8_t *y);

typedef struct {
    ev_pool_geom g;
    int32_t count_include_pad, x_zp, y_zp, left_shift, rounding;
} ev_avgpool_params;

/* mult/shift indexed by the number of taps counted (kh*kw + 1 entries). */
void ev_avgpool(const ev_avgpool_params *p, const int8_t *x, const int32_t *mult, const int32_t *shift, int8_t *y);

/* prob_shift = 31 - prob_bits; requant = 0 when the output requantization is the identity */
typedef struct {
    int32_t outer, axis_len, inner, prob_shift, requant, y_zp, left_shift, y_mult, y_shift, rounding;
} ev_softmax_params;

void ev_softmax(const ev_softmax_params *p, const int32_t *exp_table, const int8_t *x, int8_t *y);

/* Data movement: iterate `shape`; element (i0..in) moves from src_base + sum i*src_strides
 * to dst_base + sum i*dst_strides. Transpose and slice gather into a contiguous y; pad
 * fills y with its value and scatters x into the interior. */
typedef struct {
    int32_t rank, count, src_base, dst_base;
    int32_t shape[EV_MAX_DIMS], src_strides[EV_MAX_DIMS], dst_strides[EV_MAX_DIMS];
} ev_copy_params;

void ev_copy_nd(const ev_copy_params *p, const int8_t *x, int8_t *y);
void ev_fill(int32_t count, int8_t value, int8_t *y);
void ev_copy(int32_t count, const int8_t *x, int8_t *y);

/* layernorm over the last axis, `rows` rows of `c` (semantics: edgevio/lower/program.py).
 * eps is an int64 (up to 2^40): C^2 epsilon / x_scale^2, rounded. */
typedef struct {
    int32_t rows, c, x_zp, y_zp, frac_bits, y_mult, y_shift, rounding;
    int64_t eps;
} ev_layernorm_params;

void ev_layernorm(const ev_layernorm_params *p, const int32_t *gamma, const int32_t *beta, const int8_t *x, int8_t *y);

#endif /* EDGEVIO_KERNELS_H */
