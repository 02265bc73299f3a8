"""The requantization arithmetic against hand-computed cases and a big-integer transcription
of TFLite's formulas (quantization_util.cc, common.h)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edgevio.refint.arith import (INT32_MAX, INT32_MIN, multiply_by_quantized_multiplier, quantize_multiplier,
                                  rounding_divide_by_pot, srdhm)


def srdhm_ref(a: int, b: int) -> int:
    if a == b == INT32_MIN:
        return INT32_MAX
    ab = a * b
    nudge = (1 << 30) if ab >= 0 else 1 - (1 << 30)
    v = ab + nudge
    return v // (1 << 31) if v >= 0 else -((-v) // (1 << 31))  # C truncation


def rdbpot_ref(x: int, e: int) -> int:
    mask = (1 << e) - 1
    rem = x & mask
    thr = (mask >> 1) + (1 if x < 0 else 0)
    return (x >> e) + (1 if rem > thr else 0)


def mbqm_ref(x: int, m: int, shift: int, rounding: str) -> int:
    if rounding == "double":
        left, right = max(shift, 0), max(-shift, 0)
        shifted = max(INT32_MIN, min(INT32_MAX, x * (1 << left)))
        return rdbpot_ref(srdhm_ref(shifted, m), right)
    total = 31 - shift
    return max(INT32_MIN, min(INT32_MAX, (x * m + (1 << (total - 1))) >> total))


@pytest.mark.parametrize("real,expected", [
    (0.5, (1 << 30, 0)), (1.0, (1 << 30, 1)), (0.25, (1 << 30, -1)), (0.75, (3 << 29, 0)),
    (0.0, (0, 0)), (1e-12, (0, 0)), (2.0 ** 40, (INT32_MAX, 30)),
    (1.0 - 2.0 ** -40, (1 << 30, 1)),  # q rounds up to 2^31: halved, shift + 1
])
def test_quantize_multiplier_cases(real, expected):
    assert quantize_multiplier(real) == expected


def test_quantize_multiplier_rejects_negative():
    with pytest.raises(ValueError):
        quantize_multiplier(-0.1)


@given(st.floats(min_value=1e-9, max_value=1e9, allow_nan=False))
def test_quantize_multiplier_represents_real(real):
    m, shift = quantize_multiplier(real)
    assert (1 << 30) <= m <= INT32_MAX
    assert math.isclose(m * 2.0 ** (shift - 31), real, rel_tol=2.0 ** -30)


@pytest.mark.parametrize("x,e,expected", [(5, 1, 3), (-5, 1, -3), (6, 2, 2), (-6, 2, -2), (7, 1, 4), (-7, 1, -4),
                                          (4, 0, 4), (INT32_MAX, 31, 1), (INT32_MIN, 31, -1), (-1, 31, 0)])
def test_rounding_divide_by_pot_ties_away_from_zero(x, e, expected):
    assert int(rounding_divide_by_pot(x, e)) == expected


def test_srdhm_extremes():
    assert int(srdhm(INT32_MIN, INT32_MIN)) == INT32_MAX
    assert int(srdhm(INT32_MAX, INT32_MAX)) == INT32_MAX - 1
    assert int(srdhm(INT32_MIN, INT32_MAX)) == INT32_MIN + 1
    assert int(srdhm(5, 1 << 30)) == 3 and int(srdhm(-5, 1 << 30)) == -2  # nudge: halves go up


@pytest.mark.parametrize("rounding", ["double", "single"])
def test_mbqm_hand_cases(rounding):
    m, s = quantize_multiplier(0.5)
    assert list(multiply_by_quantized_multiplier(np.array([5, 4, 3, 100]), m, s, rounding)) == [3, 2, 2, 50]
    m, s = quantize_multiplier(3.0)  # positive shift: x << 2 first
    assert list(multiply_by_quantized_multiplier(np.array([7, -7]), m, s, rounding)) == [21, -21]


def test_double_and_single_rounding_differ_where_expected():
    # 5 * 0.1 = 0.5 - tiny: single rounding sees < 0.5, double rounding rounds twice up to 1
    m, s = quantize_multiplier(0.1)
    assert int(multiply_by_quantized_multiplier(5, m, s, "double")) == 1
    assert int(multiply_by_quantized_multiplier(5, m, s, "single")) == 0


def test_left_shift_saturates_before_the_multiply():
    # 4.0 = 2^30 (0.5 in Q31) * 2^3: x << 3 saturates to INT32_MAX, then halves (TFLite: UB)
    m, s = quantize_multiplier(4.0)
    assert (m, s) == (1 << 30, 3)
    assert int(multiply_by_quantized_multiplier(1 << 30, m, s, "double")) == mbqm_ref(1 << 30, m, s, "double") == 1 << 30


int32 = st.integers(INT32_MIN, INT32_MAX)


@settings(max_examples=600, deadline=None)
@given(x=int32, m=st.integers(1 << 30, INT32_MAX), shift=st.integers(-31, 30), rounding=st.sampled_from(["double", "single"]))
def test_mbqm_matches_big_integer_transcription(x, m, shift, rounding):
    assert int(multiply_by_quantized_multiplier(x, m, shift, rounding)) == mbqm_ref(x, m, shift, rounding)


@settings(max_examples=400, deadline=None)
@given(x=st.integers(-(1 << 24), 1 << 24), real=st.floats(1e-6, 0.999))
def test_mbqm_is_close_to_exact_product(x, real):
    m, shift = quantize_multiplier(real)
    exact = x * m * 2.0 ** (shift - 31)
    assert abs(int(multiply_by_quantized_multiplier(x, m, shift, "single")) - exact) <= 0.5 + 1e-9
    assert abs(int(multiply_by_quantized_multiplier(x, m, shift, "double")) - exact) <= 1.0


def test_vectorized_per_channel_broadcast():
    rng = np.random.default_rng(0)
    x = rng.integers(INT32_MIN // 4, INT32_MAX // 4, size=(3, 4, 5))
    ms = rng.integers(1 << 30, INT32_MAX, size=4)
    ss = rng.integers(-20, 3, size=4)
    got = multiply_by_quantized_multiplier(x, ms[None, :, None], ss[None, :, None], "double")
    for idx in np.ndindex(x.shape):
        assert got[idx] == mbqm_ref(int(x[idx]), int(ms[idx[1]]), int(ss[idx[1]]), "double")


from edgevio.refint.arith import FLOAT_EXACT_BOUND, float_path_ok, requant_float  # noqa: E402


@settings(max_examples=500, deadline=None)
@given(v=st.integers(-(1 << 21) + 1, (1 << 21) - 1), m=st.integers(1 << 30, INT32_MAX), shift=st.integers(-31, 0),
       ls=st.integers(0, 9), rounding=st.sampled_from(["double", "single"]))
def test_float_path_equals_integer_path(v, m, shift, ls, rounding):
    if abs(v) << ls > INT32_MAX:
        return
    want = int(multiply_by_quantized_multiplier(np.int64(v) << ls, m, shift, rounding))
    got = requant_float(np.array([float(v)]), m, shift, rounding, ls)[0]
    assert got == want


@pytest.mark.parametrize("rounding", ["double", "single"])
def test_float_path_on_ties_and_edges(rounding):
    # exact ties at every power of two, both signs, around the bound
    vs = []
    for e in range(0, 21):
        for base in (1 << e, (1 << e) - 1, (1 << e) + 1, 3 << max(e - 1, 0)):
            vs += [base, -base]
    vs = np.array([v for v in vs if abs(v) < FLOAT_EXACT_BOUND], dtype=np.int64)
    for m, shift in [(1 << 30, 0), (1 << 30, -1), (1 << 30, -7), (3 << 29, -3), (INT32_MAX, -20), ((1 << 30) + 1, -31)]:
        want = multiply_by_quantized_multiplier(vs, m, shift, rounding)
        got = requant_float(vs.astype(np.float64), m, shift, rounding)
        assert np.array_equal(got.astype(np.int64), want), (m, shift)
    assert float_path_ok(vs.astype(np.float64), -3, rounding)
    assert not float_path_ok(np.array([FLOAT_EXACT_BOUND]), -3, rounding)
