"""Exact TFLite-Micro / CMSIS-NN integer arithmetic, vectorized in numpy (int64 carriers).

This is the specification the C kernels (firmware/kernels/edgevio_arith.h) mirror bit for
bit. Formulas from TFLite's quantization_util.cc and common.h (see REFERENCE.md sec. 2):

- quantize_multiplier: real m > 0 -> (M, shift) with m ~= M * 2^(shift - 31), M in [2^30, 2^31).
- "double" rounding (TFLite default, CMSIS-NN default):
      RoundingDivideByPOT(SRDHM(sat32(x << max(shift, 0)), M), max(-shift, 0))
- "single" rounding (TFLITE_SINGLE_ROUNDING): (x * M + 2^(30 - shift)) >> (31 - shift).

Where TFLite leaves int32 overflow undefined (x << left_shift, a single-rounding result out
of range) edgevio saturates to int32, and the C kernels do the same.
"""

from __future__ import annotations

import math

import numpy as np

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
ROUNDING_MODES = ("double", "single")
# edgevio's default. "double" is the TFLite-Micro / CMSIS-NN default build; "single" rounds
# once, so it agrees with the QDQ model's own definition (onnxruntime): measured on the test
# models, >= 99.7% of final outputs identical with single rounding against 93-96% with double,
# whose second rounding compounds layer after layer (README, "Rounding").
DEFAULT_ROUNDING = "single"


def quantize_multiplier(real: float) -> tuple[int, int]:
    """TFLite QuantizeMultiplier: real = M * 2^(shift-31), M a Q31 in [2^30, 2^31)."""
    if real < 0:
        raise ValueError(f"negative multiplier {real}")
    if real == 0.0:
        return 0, 0
    q, shift = math.frexp(real)  # real = q * 2^shift, q in [0.5, 1)
    q_fixed = _round_half_away(q * (1 << 31))
    if q_fixed == (1 << 31):
        q_fixed //= 2
        shift += 1
    if shift < -31:
        return 0, 0
    if shift > 30:
        # TFLite (single-rounding build) clamps; we clamp in both modes for one definition.
        return INT32_MAX, 30
    return int(q_fixed), int(shift)


def _round_half_away(v: float) -> int:
    return int(math.floor(v + 0.5)) if v >= 0 else -int(math.floor(-v + 0.5))


def quantize_multipliers(reals) -> tuple[np.ndarray, np.ndarray]:
    pairs = [quantize_multiplier(float(r)) for r in np.asarray(reals, dtype=np.float64).ravel()]
    m = np.array([p[0] for p in pairs], dtype=np.int32)
    s = np.array([p[1] for p in pairs], dtype=np.int32)
    return m, s


def sat32(x: np.ndarray) -> np.ndarray:
    return np.clip(x, INT32_MIN, INT32_MAX)


def _trunc_div_pow2_31(v: np.ndarray) -> np.ndarray:
    """C's truncating division of an int64 by 2^31."""
    q = np.abs(v) >> 31
    return np.where(v < 0, -q, q)


def srdhm(a, b) -> np.ndarray:
    """SaturatingRoundingDoublingHighMul(int32 a, int32 b) -> int32 (gemmlowp)."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    ab = a * b
    nudge = np.where(ab >= 0, np.int64(1 << 30), np.int64(1 - (1 << 30)))
    res = _trunc_div_pow2_31(ab + nudge)
    overflow = (a == INT32_MIN) & (b == INT32_MIN)
    return np.where(overflow, np.int64(INT32_MAX), res)


def rounding_divide_by_pot(x, exponent) -> np.ndarray:
    """RoundingDivideByPOT: x / 2^exponent rounded half away from zero (exponent 0..31)."""
    x = np.asarray(x, dtype=np.int64)
    e = np.asarray(exponent, dtype=np.int64)
    mask = (np.int64(1) << e) - 1
    remainder = x & mask
    threshold = (mask >> 1) + (x < 0)
    return (x >> e) + (remainder > threshold)


def multiply_by_quantized_multiplier(x, multiplier, shift, rounding: str = "double") -> np.ndarray:
    """Requantize int32 accumulators: ~round(x * M * 2^(shift-31)), exact TFLite semantics.

    `multiplier` and `shift` broadcast against `x` (per-channel arrays allowed).
    Returns int64 values within int32 range.
    """
    x = np.asarray(x, dtype=np.int64)
    m = np.asarray(multiplier, dtype=np.int64)
    s = np.asarray(shift, dtype=np.int64)
    # Saturation can only bite when some shift is positive (a multiplier >= 1): skip it otherwise.
    any_left = bool(np.any(s > 0))
    if rounding == "double":
        left = np.maximum(s, 0)
        right = np.maximum(-s, 0)
        shifted = sat32(x << left) if any_left else x
        return rounding_divide_by_pot(srdhm(shifted, m), right)
    if rounding == "single":
        total = 31 - s
        res = (x * m + (np.int64(1) << (total - 1))) >> total
        return sat32(res) if any_left else res
    raise ValueError(f"unknown rounding mode {rounding!r} (expected one of {ROUNDING_MODES})")


def saturate_int8(x) -> np.ndarray:
    return np.clip(x, -128, 127).astype(np.int8)


# ---- the same arithmetic on float64 carriers, for the interpreter's hot loops -------------
# Exact by construction, not approximately: with |v| < 2^21 and M < 2^31 every product v * M
# is an integer below 2^52, so it and its power-of-two scalings are exact in float64, and
# floor/ceil of (u +- 0.5) reproduce the integer roundings (see tests/test_arith.py, which
# checks the two paths agree on the whole domain's edges and random samples).
FLOAT_EXACT_BOUND = float(1 << 21)


def _round_half_up(u: np.ndarray) -> np.ndarray:
    return np.floor(u + 0.5)


def _round_half_away(u: np.ndarray) -> np.ndarray:
    return np.where(u >= 0, np.floor(u + 0.5), np.ceil(u - 0.5))


def float_path_ok(v: np.ndarray, shift, rounding: str) -> bool:
    """True when requant_float gives exactly multiply_by_quantized_multiplier's result."""
    if rounding == "double" and np.any(np.asarray(shift) > 0):
        return False  # x << shift would need TFLite's int32 saturation
    return v.size == 0 or float(np.max(np.abs(v))) < FLOAT_EXACT_BOUND


def requant_float(v: np.ndarray, multiplier, shift, rounding: str, left_shift: int = 0) -> np.ndarray:
    """multiply_by_quantized_multiplier(v << left_shift, M, shift) on float64 integer values.

    Precondition: float_path_ok(v, shift, rounding). The result is float64, integer valued;
    callers clamp to int8 next, so int32 saturation of a large single-rounding result
    cannot change the final value.
    """
    m = np.asarray(multiplier, dtype=np.float64)
    s = np.asarray(shift, dtype=np.int64)
    if rounding == "single":
        # (x * M + 2^(30 - shift)) >> (31 - shift), with x = v * 2^left_shift
        return _round_half_up(v * (m * np.exp2((left_shift + s - 31).astype(np.float64))))
    return double_rounding_float(v * (m * np.exp2(float(left_shift - 31))), np.exp2((-np.maximum(-s, 0)).astype(np.float64)))


def double_rounding_float(u: np.ndarray, pot) -> np.ndarray:
    """The "double" rounding of u = v * M / 2^31 (float64, exact), then times pot = 2^-e:
    SRDHM rounds u half up for u >= 0 and half toward zero below 0, then
    RoundingDivideByPOT(., e) rounds half away from zero."""
    r = np.where(u >= 0, np.floor(u + 0.5), -np.ceil(-u - 0.5))
    return _round_half_away(r * pot)
