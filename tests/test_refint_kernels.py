"""The vectorized reference kernels against naive loops over the program.py formulas,
computed with Python integers and arith.multiply_by_quantized_multiplier element by element."""

import numpy as np
import pytest

from edgevio.refint import kernels as K
from edgevio.refint.arith import multiply_by_quantized_multiplier as mbqm
from edgevio.refint.arith import quantize_multipliers


def naive_conv(x, w, b, m, s, p, rounding):
    n, c, h, wd = x.shape
    co, cg, kh, kw = w.shape
    top, left, bottom, right = p["pads"]
    (sh, sw), (dh, dw), g = p["strides"], p["dilations"], p["groups"]
    ho = (h + top + bottom - dh * (kh - 1) - 1) // sh + 1
    wo = (wd + left + right - dw * (kw - 1) - 1) // sw + 1
    y = np.zeros((n, co, ho, wo), dtype=np.int64)
    og = co // g
    for bi in range(n):
        for o in range(co):
            gi = o // og
            for i in range(ho):
                for j in range(wo):
                    acc = int(b[o])
                    for ci in range(cg):
                        for u in range(kh):
                            for v in range(kw):
                                r, q = i * sh + u * dh - top, j * sw + v * dw - left
                                if 0 <= r < h and 0 <= q < wd:
                                    acc += (int(x[bi, gi * cg + ci, r, q]) - p["x_zp"]) * int(w[o, ci, u, v])
                    val = int(mbqm(acc, int(m[o]), int(s[o]), rounding)) + p["y_zp"]
                    y[bi, o, i, j] = min(max(val, p["act_min"]), p["act_max"])
    return y.astype(np.int8)


CONV_CASES = [
    dict(c=3, co=4, hw=(5, 6), k=(3, 3), strides=[1, 1], pads=[1, 1, 1, 1], dil=[1, 1], g=1),
    dict(c=4, co=6, hw=(1, 11), k=(1, 5), strides=[1, 2], pads=[0, 2, 0, 1], dil=[1, 1], g=2),
    dict(c=5, co=5, hw=(6, 6), k=(3, 3), strides=[2, 2], pads=[1, 0, 1, 2], dil=[1, 1], g=5),  # depthwise
    dict(c=3, co=2, hw=(7, 7), k=(2, 2), strides=[1, 1], pads=[0, 0, 0, 0], dil=[2, 3], g=1),
    dict(c=6, co=3, hw=(4, 4), k=(1, 1), strides=[1, 1], pads=[0, 0, 0, 0], dil=[1, 1], g=1),
]


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("case", range(len(CONV_CASES)))
def test_conv_matches_naive_loops(case, rounding):
    cfg = CONV_CASES[case]
    rng = np.random.default_rng(case)
    x = rng.integers(-128, 128, size=(2, cfg["c"]) + cfg["hw"], dtype=np.int8)
    w = rng.integers(-127, 128, size=(cfg["co"], cfg["c"] // cfg["g"]) + cfg["k"], dtype=np.int8)
    b = rng.integers(-5000, 5000, size=cfg["co"]).astype(np.int32)
    m, s = quantize_multipliers(rng.uniform(1e-4, 3e-2, size=cfg["co"]))
    p = {"strides": cfg["strides"], "pads": cfg["pads"], "dilations": cfg["dil"], "groups": cfg["g"],
         "x_zp": int(rng.integers(-20, 20)), "y_zp": int(rng.integers(-10, 10)), "act_min": -128, "act_max": 100}
    got = K.conv(x, w, b, m, s, p, rounding)
    assert np.array_equal(got, naive_conv(x, w, b, m, s, p, rounding))


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_conv_large_accumulators_take_the_integer_path(rounding):
    # |acc| beyond 2^21: the float fast path must step aside and the result stay exact
    x = np.full((1, 64, 1, 3), 127, dtype=np.int8)
    w = np.full((2, 64, 1, 3), 127, dtype=np.int8)
    b = np.array([2_000_000, -3], dtype=np.int32)
    m, s = quantize_multipliers([1e-6, 3e-6])
    p = {"strides": [1, 1], "pads": [0, 1, 0, 1], "dilations": [1, 1], "groups": 1, "x_zp": -128, "y_zp": 0,
         "act_min": -128, "act_max": 127}
    assert np.array_equal(K.conv(x, w, b, m, s, p, rounding), naive_conv(x, w, b, m, s, p, rounding))


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_fc_matches_naive(rounding):
    rng = np.random.default_rng(3)
    x = rng.integers(-128, 128, size=(4, 3, 10), dtype=np.int8)
    w = rng.integers(-127, 128, size=(5, 10), dtype=np.int8)
    b = rng.integers(-999, 999, size=5).astype(np.int32)
    m, s = quantize_multipliers(rng.uniform(1e-3, 0.05, size=5))
    p = {"x_zp": 7, "y_zp": -3, "act_min": -128, "act_max": 127}
    want = np.zeros((4, 3, 5), dtype=np.int8)
    for idx in np.ndindex(4, 3):
        for o in range(5):
            acc = int(b[o]) + sum((int(x[idx][k]) - 7) * int(w[o, k]) for k in range(10))
            want[idx][o] = np.clip(int(mbqm(acc, int(m[o]), int(s[o]), rounding)) - 3, -128, 127)
    assert np.array_equal(K.fc(x, w, b, m, s, p, rounding), want)


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_add_and_mul_match_naive(rounding):
    rng = np.random.default_rng(4)
    a = rng.integers(-128, 128, size=(3, 4, 5), dtype=np.int8)
    bb = rng.integers(-128, 128, size=(1, 4, 1), dtype=np.int8)
    pa = {"a_zp": 3, "b_zp": -9, "y_zp": 2, "left_shift": 20, "a_mult": 1 << 30, "a_shift": 0,
          "b_mult": 1500000000, "b_shift": -2, "y_mult": 1800000000, "y_shift": -19, "act_min": -128, "act_max": 127}
    pm = {"a_zp": 3, "b_zp": -9, "y_zp": 2, "left_shift": 14, "y_mult": 1300000000, "y_shift": -20,
          "act_min": -128, "act_max": 127}
    got_add, got_mul = K.add_sub(a, bb, pa, rounding), K.mul(a, bb, pm, rounding)
    for idx in np.ndindex(a.shape):
        av, bv = int(a[idx]), int(bb[0, idx[1], 0])
        sa = int(mbqm((av - 3) << 20, pa["a_mult"], pa["a_shift"], rounding))
        sb = int(mbqm((bv + 9) << 20, pa["b_mult"], pa["b_shift"], rounding))
        assert got_add[idx] == np.clip(int(mbqm(sa + sb, pa["y_mult"], pa["y_shift"], rounding)) + 2, -128, 127)
        prod = (av - 3) * (bv + 9)
        assert got_mul[idx] == np.clip(int(mbqm(prod << 14, pm["y_mult"], pm["y_shift"], rounding)) + 2, -128, 127)


def test_avgpool_counts_only_real_taps():
    x = np.arange(16, dtype=np.int8).reshape(1, 1, 4, 4)
    m, s = quantize_multipliers(1.0 / np.maximum(np.arange(10), 1) / 2.0 ** 20)
    p = {"kernel": [3, 3], "strides": [1, 1], "pads": [1, 1, 1, 1], "count_include_pad": 0, "x_zp": 0, "y_zp": 0,
         "left_shift": 20}
    y = K.avgpool(x, m, s, p, "single")
    # corner (0,0) averages 0,1,4,5 over 4 taps = 2.5 -> 3 (half up); centre (1,1) averages 9 taps of mean 5
    assert y[0, 0, 0, 0] == 3 and y[0, 0, 1, 1] == 5 and y[0, 0, 3, 3] == round((10 + 11 + 14 + 15) / 4 + 0.5 - 1e-9)


def test_softmax_sums_to_one_on_its_grid():
    rng = np.random.default_rng(5)
    x = rng.integers(-128, 128, size=(6, 10), dtype=np.int8)
    scale = 0.1
    from edgevio.refint import tflite_softmax

    params, exp_table = tflite_softmax.step_constants(scale, 1 / 256, "single")
    y = K.softmax(x, exp_table, {"axis": 1, "x_zp": 0, "y_zp": -128, **params}, "single")
    real = np.exp(x * scale) / np.exp(x * scale).sum(axis=1, keepdims=True)
    assert np.abs((y.astype(int) + 128) / 256.0 - real).max() <= 1.0 / 256 + 1e-6


# ---- the lookup-table paths of the elementwise ops against their direct computation -------
ALL8 = np.arange(-128, 128, dtype=np.int8)
EDGE_ADD = [
    {"a_zp": 3, "b_zp": -9, "y_zp": 2, "left_shift": 20, "a_mult": 1 << 30, "a_shift": 0,
     "b_mult": 1500000000, "b_shift": -2, "y_mult": 1800000000, "y_shift": -19, "act_min": -128, "act_max": 127},
    # extreme zero points and multipliers, a positive input shift, a narrowed activation range
    {"a_zp": -128, "b_zp": 127, "y_zp": -128, "left_shift": 20, "a_mult": (1 << 31) - 1, "a_shift": 1,
     "b_mult": 1 << 30, "b_shift": -10, "y_mult": (1 << 31) - 1, "y_shift": -12, "act_min": -128, "act_max": 0},
    # exact halves: multipliers 2^30 with shifts that make every scaled value end in .5
    {"a_zp": 0, "b_zp": 0, "y_zp": 0, "left_shift": 20, "a_mult": 1 << 30, "a_shift": -20,
     "b_mult": 1 << 30, "b_shift": -20, "y_mult": 1 << 30, "y_shift": 0, "act_min": -128, "act_max": 127},
]


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("case", range(len(EDGE_ADD)))
@pytest.mark.parametrize("subtract", [False, True])
def test_add_sub_table_equals_direct_on_every_pair(case, rounding, subtract):
    p = EDGE_ADD[case]
    a, b = ALL8[:, None], ALL8[None, :]
    want = K._add_sub_direct(a, b, p, rounding, subtract)
    assert np.array_equal(K.add_sub(a, b, p, rounding, subtract), want)
    # broadcasting either way round, a batched operand against a const one
    bat = np.broadcast_to(ALL8[:, None, None], (256, 1, 256)).copy()
    assert np.array_equal(K.add_sub(bat, ALL8[None, None, :], p, rounding, subtract), want[:, None, :])
    col = np.repeat(ALL8[:, None], 256, axis=1)  # col[j, i] = ALL8[j]
    assert np.array_equal(K.add_sub(ALL8[None, :], col, p, rounding, subtract), want.T)


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_mul_and_requantize_tables_equal_direct(rounding):
    pm = [{"a_zp": 3, "b_zp": -9, "y_zp": 2, "left_shift": 14, "y_mult": 1300000000, "y_shift": -20,
           "act_min": -128, "act_max": 127},
          {"a_zp": -128, "b_zp": -128, "y_zp": 127, "left_shift": 15, "y_mult": 1 << 30, "y_shift": -15,
           "act_min": -50, "act_max": 127}]
    for p in pm:
        want = K._mul_direct(ALL8[:, None], ALL8[None, :], p, rounding)
        assert np.array_equal(K.mul(ALL8[:, None], ALL8[None, :], p, rounding), want)
    for zi, zo, m, s, ls in [(-7, -4, 2102686350, -22, 22), (127, -128, 1 << 30, -1, 0), (0, 0, (1 << 31) - 1, 0, 0)]:
        want = K._requantize_direct(ALL8, zi, zo, m, s, rounding, ls)
        assert np.array_equal(K.requantize(ALL8.reshape(2, 128), zi, zo, m, s, rounding, ls), want.reshape(2, 128))


def test_lut_reads_table_at_x_plus_128():
    table = np.random.default_rng(5).integers(-128, 128, size=256, dtype=np.int8)
    x = np.random.default_rng(6).integers(-128, 128, size=(7, 3, 11), dtype=np.int8)
    assert np.array_equal(K.lut(ALL8, table), table)
    assert np.array_equal(K.lut(x, table), table[x.astype(np.int64) + 128])


# ---- conv/fc on float32 columns and the fused requantization --------------------------------
MORE_CONV_CASES = [
    dict(c=6, co=6, hw=(5, 7), k=(3, 3), strides=[1, 1], pads=[1, 1, 1, 1], dil=[1, 1], g=6),  # depthwise, stride 1
    dict(c=3, co=6, hw=(1, 12), k=(1, 3), strides=[1, 1], pads=[0, 2, 0, 2], dil=[1, 2], g=3),  # channel multiplier 2
    dict(c=4, co=4, hw=(6, 5), k=(3, 2), strides=[1, 1], pads=[2, 0, 1, 1], dil=[2, 1], g=2),
    dict(c=3, co=5, hw=(3, 4), k=(1, 1), strides=[1, 1], pads=[1, 0, 0, 1], dil=[1, 1], g=1),  # padded 1x1
    dict(c=4, co=3, hw=(7, 6), k=(3, 3), strides=[2, 3], pads=[1, 1, 0, 0], dil=[1, 1], g=1),
    # the window is the whole padded plane (one output position): depthwise, dense, grouped
    dict(c=4, co=4, hw=(1, 50), k=(1, 50), strides=[1, 1], pads=[0, 0, 0, 0], dil=[1, 1], g=4),
    dict(c=3, co=5, hw=(2, 3), k=(3, 4), strides=[2, 1], pads=[1, 0, 0, 1], dil=[1, 1], g=1),
    dict(c=2, co=4, hw=(1, 7), k=(1, 7), strides=[1, 1], pads=[0, 0, 0, 0], dil=[1, 1], g=2),
    dict(c=5, co=5, hw=(1, 20), k=(1, 5), strides=[1, 1], pads=[0, 2, 0, 2], dil=[1, 2], g=5),  # CSA's depthwise, dilated
    dict(c=4, co=4, hw=(1, 60), k=(1, 25), strides=[1, 1], pads=[0, 12, 0, 12], dil=[1, 1], g=4),  # a long kernel
    dict(c=3, co=3, hw=(1, 40), k=(1, 9), strides=[1, 1], pads=[0, 8, 0, 8], dil=[1, 2], g=3),
    # 128 * sum|w| >= 2^24: too large for float32 columns, the float64 product must take over
    dict(c=132, co=2, hw=(1, 3), k=(1, 8), strides=[1, 1], pads=[0, 3, 0, 4], dil=[1, 1], g=1, wmax=True),
]


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("case", range(len(MORE_CONV_CASES)))
def test_more_conv_layouts_match_naive_loops(case, rounding):
    cfg = MORE_CONV_CASES[case]
    rng = np.random.default_rng(100 + case)
    x = rng.integers(-128, 128, size=(3, cfg["c"]) + cfg["hw"], dtype=np.int8)
    wshape = (cfg["co"], cfg["c"] // cfg["g"]) + cfg["k"]
    w = np.full(wshape, -127, dtype=np.int8) if cfg.get("wmax") else rng.integers(-127, 128, size=wshape, dtype=np.int8)
    if cfg.get("wmax"):
        x[:] = 127
        x[0, :, 0, 0] = -128
        assert K._gemm_dtype(w) == np.float64
    b = rng.integers(-5000, 5000, size=cfg["co"]).astype(np.int32)
    m, s = quantize_multipliers(rng.uniform(1e-6, 3e-2, size=cfg["co"]) / (1000 if cfg.get("wmax") else 1))
    p = {"strides": cfg["strides"], "pads": cfg["pads"], "dilations": cfg["dil"], "groups": cfg["g"],
         "x_zp": int(rng.integers(-20, 20)), "y_zp": int(rng.integers(-10, 10)), "act_min": -120, "act_max": 127}
    assert np.array_equal(K.conv(x, w, b, m, s, p, rounding), naive_conv(x, w, b, m, s, p, rounding))


def test_gemm_dtype_switches_at_the_float32_bound():
    # 128 * sum|w| just below 2^24 stays float32, and the float32 product is exact there
    k = (1 << 17) // 127 + 1  # 127 * k * 128 >= 2^24
    w_over = np.full((1, k), 127, dtype=np.int8)
    w_under = np.full((1, k - 1), 127, dtype=np.int8)
    assert 128 * 127 * (k - 1) < (1 << 24) <= 128 * 127 * k
    assert K._gemm_dtype(w_over) == np.float64 and K._gemm_dtype(w_under) == np.float32
    x = np.full((3, k - 1), -128, dtype=np.int8)
    x[1, ::2] = 127
    got = x.astype(np.float32) @ w_under.astype(np.float32).T
    assert np.array_equal(got.astype(np.int64), x.astype(np.int64) @ w_under.astype(np.int64).T)


def _naive_requant(acc, bias, m, s, p):
    out = np.empty(acc.shape, dtype=np.int64)
    for idx in np.ndindex(acc.shape):
        o = idx[-1]
        v = int(mbqm(int(acc[idx]) + int(bias[o]), int(m[o]), int(s[o]), "single")) + p["y_zp"]
        out[idx] = min(max(v, p["act_min"]), p["act_max"])
    return out


@pytest.mark.parametrize("y_zp,act", [(0, (-128, 127)), (-128, (-128, 127)), (127, (-128, 127)), (-5, (0, 90))])
@pytest.mark.parametrize("shift", [-1, -13, -21, 1])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fused_requant_equals_integer_path_on_ties_and_extremes(y_zp, act, shift, dtype):
    # M = 2^30 with t = 31 - shift makes acc * M / 2^t land exactly on halves (ties) for
    # acc = 2^(t-31) mod 2^(t-30); extremes +-(2^21 - 1) and a random sample complete it.
    bound = (1 << 21) - 1
    t = 31 - shift
    rng = np.random.default_rng(t + y_zp + 128)
    step = 1 << max(t - 31, 0)
    ties = np.array([step, -step, 3 * step, -3 * step, (1 << 20) + step, -(1 << 20) - step])
    edges = np.array([0, 1, -1, bound - 4000, -bound + 4000, 2, -2])
    acc = np.concatenate([ties, edges, rng.integers(-bound + 4000, bound - 4000, size=200)])
    acc = acc[np.abs(acc) < (1 << 24) if dtype == np.float32 else slice(None)]
    m = np.array([1 << 30, (1 << 31) - 1, 1518500250], dtype=np.int32)
    s = np.full(3, shift, dtype=np.int32)
    bias = np.array([0, -4000, 3999], dtype=np.int64)
    p = {"y_zp": y_zp, "act_min": act[0], "act_max": act[1]}
    a = np.repeat(acc[:, None], 3, axis=1).astype(dtype)
    got = K._requant_acc(a.copy(), bias, m, s, p, "single", bound, (3,))
    assert got.dtype == np.int8
    assert np.array_equal(got.astype(np.int64), _naive_requant(acc[:, None].repeat(3, axis=1), bias, m, s, p))


def test_requant_acc_falls_back_beyond_the_float_bounds():
    # a net right shift of 52 rules out folding y_zp into the constant; bound 2^21 rules out
    # the float path altogether: both fallbacks must agree with the integer transcription
    acc = np.array([[0.0], [1.0], [-(1 << 20)], [(1 << 21) - 1], [-(1 << 21) + 1], [12345.0]])
    p = {"y_zp": 100, "act_min": -128, "act_max": 127}
    for shift, bound in [(-21, (1 << 21) - 1), (-3, 1 << 21), (-21, 1 << 21)]:
        m, s, bias = np.array([(1 << 31) - 1], dtype=np.int32), np.array([shift], dtype=np.int32), np.array([0])
        got = K._requant_acc(acc.copy(), bias, m, s, p, "single", bound, (1,))
        assert np.array_equal(got.astype(np.int64), _naive_requant(acc.astype(np.int64), bias, m, s, p))


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_fc_float64_path_for_large_weights(rounding):
    rng = np.random.default_rng(9)
    k = 1100  # 128 * 127 * 1100 > 2^24
    w = np.full((2, k), 127, dtype=np.int8)
    w[1, ::3] = -128 + 1
    assert K._gemm_dtype(w) == np.float64
    x = rng.integers(-128, 128, size=(3, k), dtype=np.int8)
    b = np.array([7, -9], dtype=np.int32)
    m, s = quantize_multipliers([1e-6, 2e-6])
    p = {"x_zp": 5, "y_zp": -1, "act_min": -128, "act_max": 127}
    acc = (x.astype(np.int64) - 5) @ w.astype(np.int64).T + b
    want = np.clip(np.vectorize(lambda v, o: int(mbqm(int(v), int(m[o]), int(s[o]), rounding)))(acc, np.arange(2)) - 1, -128, 127)
    assert np.array_equal(K.fc(x, w, b, m, s, p, rounding), want)


AVGPOOL_CASES = [
    dict(hw=(6, 6), k=[3, 3], strides=[1, 1], pads=[1, 1, 1, 1], cip=0),
    dict(hw=(6, 6), k=[3, 3], strides=[1, 1], pads=[1, 1, 1, 1], cip=1),
    dict(hw=(7, 9), k=[2, 3], strides=[2, 2], pads=[0, 1, 1, 0], cip=0),
    dict(hw=(16, 16), k=[2, 2], strides=[2, 2], pads=[0, 0, 0, 0], cip=0),
    dict(hw=(1, 50), k=[1, 50], strides=[1, 50], pads=[0, 0, 0, 0], cip=1),  # global
    dict(hw=(6, 6), k=[6, 6], strides=[1, 1], pads=[0, 0, 0, 0], cip=1),  # global
    dict(hw=(2, 200), k=[2, 100], strides=[1, 100], pads=[0, 0, 0, 0], cip=1),  # int32 window sums
    dict(hw=(5, 7), k=[2, 3], strides=[1, 1], pads=[0, 0, 0, 0], cip=0),
    dict(hw=(4, 5), k=[3, 2], strides=[1, 1], pads=[2, 0, 1, 1], cip=1),
    dict(hw=(1, 40), k=[1, 150], strides=[1, 1], pads=[0, 60, 0, 60], cip=1),  # int32, stride 1
    dict(hw=(1, 40), k=[1, 150], strides=[1, 1], pads=[0, 60, 0, 60], cip=0),  # table too large: direct
]


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("case", range(len(AVGPOOL_CASES)))
@pytest.mark.parametrize("x_zp,y_zp", [(0, 0), (-128, 127), (127, -128), (5, -3)])
def test_avgpool_table_equals_direct(case, rounding, x_zp, y_zp):
    cfg = AVGPOOL_CASES[case]
    kk = cfg["k"][0] * cfg["k"][1]
    rng = np.random.default_rng(case + 17 * (x_zp + 128))
    x = rng.integers(-128, 128, size=(3, 2) + cfg["hw"], dtype=np.int8)
    x[0] = 127  # window sums at their extremes
    x[1] = -128
    ls = 20 if kk < 64 else 16
    m, s = quantize_multipliers(0.7 / np.maximum(np.arange(kk + 1), 1) / 2.0 ** ls)
    p = {"kernel": cfg["k"], "strides": cfg["strides"], "pads": cfg["pads"], "count_include_pad": cfg["cip"],
         "x_zp": x_zp, "y_zp": y_zp, "left_shift": ls}
    assert np.array_equal(K.avgpool(x, m, s, p, rounding), K._avgpool_direct(x, m, s, p, rounding))


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_elementwise_tables_with_a_single_value_operand(rounding):
    pa, pm = EDGE_ADD[1], {"a_zp": 3, "b_zp": -9, "y_zp": 2, "left_shift": 14, "y_mult": 1300000000,
                           "y_shift": -20, "act_min": -128, "act_max": 127}
    x = np.broadcast_to(ALL8, (3, 256)).copy()
    for v in (-128, -1, 0, 127):
        c = np.array([v], dtype=np.int8)
        for got, want in [(K.add_sub(x, c, pa, rounding, True), K._add_sub_direct(x, c, pa, rounding, True)),
                          (K.add_sub(c, x, pa, rounding), K._add_sub_direct(c, x, pa, rounding)),
                          (K.mul(x, c.reshape(1, 1), pm, rounding), K._mul_direct(x, c.reshape(1, 1), pm, rounding)),
                          (K.mul(c, x, pm, rounding), K._mul_direct(c, x, pm, rounding))]:
            assert got.shape == want.shape and np.array_equal(got, want)


@pytest.mark.parametrize("rows", [5, 6000])
@pytest.mark.parametrize("y_zp,act", [(-128, (-128, 127)), (127, (-128, 127)), (3, (-20, 60))])
def test_fused_requant_large_arrays_equal_vectorized_integer_path(rows, y_zp, act):
    rng = np.random.default_rng(rows + y_zp + 200)
    bound = (1 << 21) - 1
    acc = rng.integers(-(1 << 20), 1 << 20, size=(rows, 3))
    acc[0] = [0, (1 << 20) - 1, -(1 << 20)]
    m = np.array([1 << 30, (1 << 31) - 1, 1518500250], dtype=np.int32)
    s = np.array([-1, -13, -20], dtype=np.int32)
    bias = np.array([0, -4000, 3999], dtype=np.int64)
    p = {"y_zp": y_zp, "act_min": act[0], "act_max": act[1]}
    got = K._requant_acc(acc.astype(np.float32), bias, m, s, p, "single", bound, (3,))
    want = np.clip(mbqm(acc + bias, m.astype(np.int64), s.astype(np.int64), "single") + y_zp, *act)
    assert np.array_equal(got.astype(np.int64), want)


@pytest.mark.parametrize("y_zp", [-128, 0, 127])
def test_fused_requant_at_its_exactness_limit(y_zp):
    # per-channel bounds chosen so bound*M + 2^(t-1) + |y_zp + 128|*2^t is just below 2^53
    # (fused) or just at it (not fused): both must equal the integer path on the extremes
    off = y_zp + 128
    m = np.array([(1 << 31) - 1, 1 << 30, 1518500250], dtype=np.int32)
    s = np.array([-9, -12, -2], dtype=np.int32)
    t = 31 - s.astype(np.int64)
    limit = [((1 << 53) - 1 - (1 << int(tc - 1)) - off * (1 << int(tc))) // int(mc) for mc, tc in zip(m, t)]
    p = {"y_zp": y_zp, "act_min": -128, "act_max": 127}
    for bound, mode in [(np.array(limit), "fused"), (np.array(limit) + 1, None)]:
        rq = K._Requant(np.zeros(3, dtype=np.int64), m, s, p, "single", bound, (3,))
        assert mode is None or rq.mode == mode
        if mode is None:
            assert rq.mode != "fused"
        acc = np.array([[b, -b, b - 1, 1 - b, 0, 1, -1] for b in bound]).T  # (7, 3)
        acc = np.concatenate([acc, np.random.default_rng(1).integers(-bound, bound, size=(500, 3))])
        want = np.clip(mbqm(acc, m.astype(np.int64), s.astype(np.int64), "single") + y_zp, -128, 127)
        for dtype in (np.float64, np.float32):
            if dtype == np.float32 and bound.max() >= (1 << 24):
                continue
            assert np.array_equal(rq(acc.astype(dtype)).astype(np.int64), want)


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("reals,mode", [([1e-3, 5e-4, 2e-3], "fused"), ([2e-6, 1e-5, 3e-7], "floor")])
def test_conv_accumulators_beyond_2_21_match_naive(rounding, reals, mode):
    # (128 + |zp|) * sum|w| above 2^21 but the fused float64 path still exact per channel
    rng = np.random.default_rng(21)
    w = rng.choice(np.array([-127, 127], dtype=np.int8), size=(3, 32, 1, 5))
    x = rng.integers(-128, 128, size=(2, 32, 1, 11), dtype=np.int8)
    x[0] = np.where(w[0, :, :, :1] > 0, 127, -128)  # channel 0's products all large, positive
    b = np.array([100000, -5, 7], dtype=np.int32)
    m, s = quantize_multipliers(reals)
    p = {"strides": [1, 2], "pads": [0, 2, 0, 2], "dilations": [1, 1], "groups": 1, "x_zp": -20, "y_zp": 3,
         "act_min": -128, "act_max": 127}
    assert int(K._acc_bounds(w, b, -20).max()) >= (1 << 21)
    if rounding == "single":
        assert K._gemm(w, b, m, s, p, rounding, 1, (3, 1, 1)).requant.mode == mode
    assert np.array_equal(K.conv(x, w, b, m, s, p, rounding), naive_conv(x, w, b, m, s, p, rounding))


@pytest.mark.parametrize("orientation", ["normal", "transposed"])
def test_conv_product_orientations_match_naive(orientation):
    cfg = CONV_CASES[1]  # grouped, strided, 1-D
    rng = np.random.default_rng(31)
    x = rng.integers(-128, 128, size=(2, cfg["c"]) + cfg["hw"], dtype=np.int8)
    w = rng.integers(-127, 128, size=(cfg["co"], cfg["c"] // cfg["g"]) + cfg["k"], dtype=np.int8)
    b = rng.integers(-5000, 5000, size=cfg["co"]).astype(np.int32)
    m, s = quantize_multipliers(rng.uniform(1e-4, 3e-2, size=cfg["co"]))
    p = {"strides": cfg["strides"], "pads": cfg["pads"], "dilations": cfg["dil"], "groups": cfg["g"],
         "x_zp": 4, "y_zp": -3, "act_min": -128, "act_max": 127}
    plan = K._gemm(w, b, m, s, p, "single", cfg["g"], (cfg["co"], 1, 1))

    class Always(dict):
        def get(self, key, default=None):
            return orientation

    plan.orientation = Always()
    try:
        assert np.array_equal(K.conv(x, w, b, m, s, p, "single"), naive_conv(x, w, b, m, s, p, "single"))
    finally:
        plan.orientation = {}


@pytest.mark.parametrize("fuse", [True, False], ids=["fused", "unfused"])
@pytest.mark.parametrize("y_zp,act", [(0, (-128, 127)), (-128, (-128, 127)), (-5, (0, 90))])
@pytest.mark.parametrize("shift", [0, -1, -13, -21])
def test_double_requant_mode_equals_integer_path_on_ties_and_extremes(y_zp, act, shift, fuse, monkeypatch):
    """The precomputed double-rounding modes (|acc + bias| < 2^21, no left shift): the one
    floor with its masked correction where exact, else the two roundings in float64;
    against the int64 transcription, on SRDHM ties (M = 2^30: acc * M / 2^31 = acc / 2),
    RoundingDivideByPOT ties and the edges."""
    if not fuse:
        monkeypatch.setattr(K._Requant, "_fuse_double", lambda *a: False)
    bound = (1 << 21) - 1
    rng = np.random.default_rng(-shift + y_zp + 300)
    ties = np.array([1, -1, 3, -3, 5, -5, (1 << 20) + 1, -(1 << 20) - 1])
    edges = np.array([0, 2, -2, bound - 4000, -bound + 4000])
    acc = np.concatenate([ties, edges, rng.integers(-bound + 4000, bound - 4000, size=300)])
    m = np.array([1 << 30, (1 << 31) - 1, 1518500250], dtype=np.int32)
    s = np.full(3, shift, dtype=np.int32)
    bias = np.array([0, -4000, 3999], dtype=np.int64)
    p = {"y_zp": y_zp, "act_min": act[0], "act_max": act[1]}
    req = K._Requant(bias, m, s, p, "double", bound, (3,))
    # fused while |u + ramp| fits float64's 53 bits in units of 2^-(31+s):
    # bound * M + 2^30 + 2^(30+s) + 2^32 + (y_zp + 128) 2^(31+s), see _fuse_double
    off, sc = y_zp + 128, -shift
    fits = all(bound * int(mc) + (1 << 30) + ((1 << (30 + sc)) if sc else 0) + (1 << 32)
               + off * (1 << (31 + sc)) < (1 << 53) for mc in m)
    assert req.mode == ("fused_double" if fuse and fits else "double")
    assert fits or shift == -21  # the fused path is what is tested at the usual shifts
    got = req(np.repeat(acc[:, None], 3, axis=1).astype(np.float32))
    want = np.clip(mbqm(acc[:, None] + bias, m.astype(np.int64), s.astype(np.int64), "double") + y_zp, *act)
    assert np.array_equal(got.astype(np.int64), want)


@pytest.mark.parametrize("y_zp", [3, 4, -128])  # odd, even and zero offsets y_zp + 128
@pytest.mark.parametrize("shift", [0, -1, -2, -7, -13])
def test_fused_double_rounding_on_both_rounding_steps_ties(shift, y_zp):
    """Accumulators whose SRDHM result h sits exactly on a RoundingDivideByPOT tie
    (h = k 2^s + 2^(s-1), both signs) or one off it, with M = 2^30 (so h = floor((acc + 1) / 2))
    and with random multipliers: the fused one-floor form against the int64 transcription."""
    s = -shift
    k = np.arange(-40, 40)
    half = (1 << (s - 1)) if s else 0
    h = np.concatenate([k * (1 << s) + half, -(k * (1 << s) + half)])
    acc = np.unique(np.concatenate([2 * h + d for d in (-2, -1, 0, 1, 2)]))
    rng = np.random.default_rng(s)
    m = np.concatenate([[1 << 30, (1 << 31) - 1], rng.integers(1 << 30, 1 << 31, size=6)]).astype(np.int32)
    sh = np.full(m.size, shift, dtype=np.int32)
    bias = np.zeros(m.size, dtype=np.int64)
    p = {"y_zp": y_zp, "act_min": -128, "act_max": 127}
    req = K._Requant(bias, m, sh, p, "double", int(np.abs(acc).max()), (m.size,))
    assert req.mode == "fused_double"
    got = req(np.repeat(acc[:, None], m.size, axis=1).astype(np.float64))
    want = np.clip(mbqm(acc[:, None], m.astype(np.int64), sh.astype(np.int64), "double") + y_zp, -128, 127)
    assert np.array_equal(got.astype(np.int64), want)


@pytest.mark.parametrize("hw, k", [((1, 50), (1, 50)), ((6, 6), (6, 6)), ((8, 8), (8, 8)), ((7, 9), (2, 4)), ((4, 6), (1, 3))])
def test_maxpool_tiles_equal_taps(hw, k):
    """A global pool of many taps takes the one-reduction path, other windows the taps;
    maxpool_taps is the definition (here including rows and columns that fit no whole
    window, dropped by both)."""
    x = np.random.default_rng(sum(hw)).integers(-128, 128, size=(3, 5) + hw, dtype=np.int8)
    p = {"kernel": list(k), "strides": list(k), "pads": [0, 0, 0, 0], "dilations": [1, 1]}
    got = K.maxpool(x, p)
    assert got.dtype == np.int8 and np.array_equal(got, K.maxpool_taps(x, p))
    ho, wo = hw[0] // k[0], hw[1] // k[1]
    assert got[1, 2, ho - 1, wo - 1] == x[1, 2, (ho - 1) * k[0]:ho * k[0], (wo - 1) * k[1]:wo * k[1]].max()


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_elementwise_plans_equal_the_kernels(rounding):
    """add_sub_plan / mul_plan (the table found once per step) give add_sub / mul's values,
    on int8 operands (table) and on wider ones (direct), broadcasting either way."""
    rng = np.random.default_rng(7)
    a = rng.integers(-128, 128, size=(2, 6, 5), dtype=np.int8)
    b = rng.integers(-128, 128, size=(2, 6, 1), dtype=np.int8)
    ma, sa = quantize_multipliers(np.array([0.4]))
    my, sy = quantize_multipliers(np.array([0.9 / 2 ** 20]))
    pa = {"a_zp": 3, "b_zp": -5, "y_zp": 2, "left_shift": 20, "a_mult": int(ma[0]), "a_shift": int(sa[0]),
          "b_mult": int(ma[0]), "b_shift": int(sa[0]), "y_mult": int(my[0]), "y_shift": int(sy[0]),
          "act_min": -128, "act_max": 127}
    pm = {"a_zp": 3, "b_zp": -5, "y_zp": 2, "left_shift": 0, "y_mult": int(ma[0]), "y_shift": int(sa[0]) - 7,
          "act_min": -100, "act_max": 127}
    for sub in (False, True):
        run = K.add_sub_plan(pa, rounding, sub)
        assert np.array_equal(run(a, b), K._add_sub_direct(a, b, pa, rounding, sub))
        assert np.array_equal(run(b, a), K.add_sub(b, a, pa, rounding, sub))
        assert np.array_equal(run(a.astype(np.int16), b), K._add_sub_direct(a, b, pa, rounding, sub))
    run = K.mul_plan(pm, rounding)
    assert np.array_equal(run(a, b), K._mul_direct(a, b, pm, rounding))
    assert np.array_equal(run(a.astype(np.int32), b), K._mul_direct(a, b, pm, rounding))
    # the bound runner (index buffer made once), either operand broadcast, biased output
    for op, p in (("add", pa), ("sub", pa), ("mul", pm)):
        table = K.elementwise_table(op, p, rounding)
        for x1, x2 in ((a, b), (b, a), (a, a[::-1].copy())):
            want = K._lookup2(table, x1, x2)
            out = np.empty(want.shape, np.int8)
            assert K.elementwise_runner(table, x1.shape, x2.shape)(x1, x2, out) is out
            assert np.array_equal(out, want)
            K.elementwise_runner(table, x1.shape, x2.shape, biased_out=True)(x1, x2, out)
            assert np.array_equal(out.view(np.uint8) ^ 0x80, want.view(np.uint8))


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("biased_out", [False, True])
def test_conv_runner_equals_naive_loops(rounding, biased_out):
    """The bound conv runners (buffers and views made once) compute conv's values, on every
    layout they take (stride 1: im2col 1x1, padded, dilated, grouped; depthwise), into `out`
    run after run; biased_out gives the bits of y + 128."""
    bound = depthwise = 0
    for k, cfg in enumerate(CONV_CASES + MORE_CONV_CASES):
        rng = np.random.default_rng(300 + k)
        n = 3
        wshape = (cfg["co"], cfg["c"] // cfg["g"]) + cfg["k"]
        w = rng.integers(-127, 128, size=wshape, dtype=np.int8)
        b = rng.integers(-5000, 5000, size=cfg["co"]).astype(np.int32)
        m, s = quantize_multipliers(rng.uniform(1e-6, 3e-2, size=cfg["co"]) / (1000 if cfg.get("wmax") else 1))
        p = {"strides": cfg["strides"], "pads": cfg["pads"], "dilations": cfg["dil"], "groups": cfg["g"],
             "x_zp": int(rng.integers(-20, 20)), "y_zp": int(rng.integers(-10, 10)), "act_min": -120, "act_max": 127,
             "x_shape4": [1, cfg["c"], *cfg["hw"]]}
        plan = K.conv_plan(w, b, m, s, p, rounding)
        run = (K.conv_runner(plan, w.shape, p, (n, cfg["c"]) + cfg["hw"], biased_out)
               or K.depthwise_runner(plan, w.shape, p, (n, cfg["c"]) + cfg["hw"], biased_out))
        if run is None:
            continue
        bound += 1
        depthwise += cfg["g"] == cfg["c"] == cfg["co"]
        out = None
        for rep in range(2):  # the second run reuses every buffer
            x = rng.integers(-128, 128, size=(n, cfg["c"]) + cfg["hw"], dtype=np.int8)
            want = naive_conv(x, w, b, m, s, p, rounding)
            out = np.empty(want.shape, np.int8) if out is None else out
            got = run(x, out)
            assert got is out
            assert np.array_equal(out.view(np.uint8) ^ 0x80 if biased_out else out, want.view(np.uint8) if biased_out else want)
    assert bound >= 9 and depthwise >= 4


def _single_rounding_exact(acc, bias, m, s, p):
    """Single rounding in Python integers (no int64 carrier), clamped: the int64 mode's spec."""
    out = np.empty(acc.shape, dtype=np.int64)
    for idx in np.ndindex(acc.shape):
        o = idx[-1]
        t = 31 - int(s[o])
        v = (((int(acc[idx]) + int(bias[o])) * int(m[o]) + (1 << (t - 1))) >> t) + p["y_zp"]
        out[idx] = min(max(v, p["act_min"]), p["act_max"])
    return out


@pytest.mark.parametrize("y_zp,act", [(-128, (-128, 127)), (0, (-128, 127)), (127, (-128, 127)), (-5, (0, 90))])
@pytest.mark.parametrize("shifts", [(-21, -22, -25), (-29, -30, -31), (-3, -22, 2)])
def test_int64_requant_equals_exact_single_rounding(y_zp, act, shifts):
    """Mode int64 (net right shifts past float64's 52 bits, or bound * M past 2^53) is the
    exact single rounding, with y_zp folded into the constant where it fits and added after
    the shift where it does not; ties land exactly on halves (M = 2^30)."""
    m = np.array([1 << 30, (1 << 31) - 1, 1518500250], dtype=np.int32)
    s = np.array(shifts, dtype=np.int32)
    bias = np.array([0, -(1 << 27), (1 << 27) - 1], dtype=np.int64)
    p = {"y_zp": y_zp, "act_min": act[0], "act_max": act[1]}
    for bound in (1 << 28, (1 << 31) - 1):
        rq = K._Requant(bias, m, s, p, "single", bound, (3,))
        assert rq.mode == "int64"
        rng = np.random.default_rng(bound % 1000 + y_zp + 128)
        lim = bound - (1 << 27)
        t = 31 - s.astype(np.int64)
        ties = np.stack([np.int64(1) << np.maximum(t - 31, 0)] * 4) * np.array([[1], [-1], [3], [-3]])
        ties = np.where(np.abs(ties) <= lim, ties, 0)  # within the bound the mode was built for
        acc = np.concatenate([ties, [[lim] * 3, [-lim] * 3, [0] * 3, [1] * 3, [-1] * 3],
                              rng.integers(-lim, lim, size=(300, 3))]).astype(np.int64)
        want = _single_rounding_exact(acc, bias, m, s, p)
        assert np.array_equal(rq(acc.astype(np.float64)).astype(np.int64), want)
        y = np.empty(acc.shape, np.uint8)
        rq.int64_epilogue(acc.shape)(acc.astype(np.float64), y)  # the bound runners' form: y + 128
        assert np.array_equal(y.astype(np.int64) - 128, want)


def test_int64_requant_folds_the_offset_only_where_it_fits():
    m, s = np.array([(1 << 31) - 1], dtype=np.int32), np.array([-30], dtype=np.int32)  # t = 61
    p = {"y_zp": 100, "act_min": -128, "act_max": 127}
    zero = np.zeros(1, dtype=np.int64)
    assert K._Requant(zero, m, s, p, "single", 1 << 20, (1,)).off64 is not None  # 228 * 2^61 > 2^63
    assert K._Requant(zero, m, s, {**p, "y_zp": -128}, "single", 1 << 20, (1,)).off64 is None
    # bound * M + 2^60 past 2^63: no exact int64 path, the general one
    assert K._Requant(zero, m, s, p, "single", 1 << 32, (1,)).mode == "int"


@pytest.mark.parametrize("biased_out", [False, True])
def test_runners_in_int64_mode_equal_naive_loops(biased_out):
    """conv_runner, depthwise_runner and fc_runner bind the int64 requantization (multipliers
    so small that the net right shift is past 52 bits) and compute conv's / fc's exact values."""
    seen = set()
    for k, cfg in enumerate(CONV_CASES + MORE_CONV_CASES):
        rng = np.random.default_rng(900 + k)
        n = 2
        wshape = (cfg["co"], cfg["c"] // cfg["g"]) + cfg["k"]
        w = rng.integers(-127, 128, size=wshape, dtype=np.int8)
        b = rng.integers(-5000, 5000, size=cfg["co"]).astype(np.int32)
        m, s = quantize_multipliers(rng.uniform(2e-8, 4e-7, size=cfg["co"]))
        p = {"strides": cfg["strides"], "pads": cfg["pads"], "dilations": cfg["dil"], "groups": cfg["g"],
             "x_zp": int(rng.integers(-20, 20)), "y_zp": int(rng.integers(-10, 10)), "act_min": -120, "act_max": 127,
             "x_shape4": [1, cfg["c"], *cfg["hw"]]}
        plan = K.conv_plan(w, b, m, s, p, "single")
        assert plan.requant.mode == "int64"
        x_shape = (n, cfg["c"]) + cfg["hw"]
        for name, runner in (("conv", K.conv_runner), ("depthwise", K.depthwise_runner)):
            run = runner(plan, w.shape, p, x_shape, biased_out)
            if run is None:
                continue
            seen.add(name)
            out = None
            for rep in range(2):  # the second run reuses every buffer
                x = rng.integers(-128, 128, size=x_shape, dtype=np.int8)
                want = naive_conv(x, w, b, m, s, p, "single")
                out = np.empty(want.shape, np.int8) if out is None else out
                run(x, out)
                assert np.array_equal(out.view(np.uint8) ^ 0x80 if biased_out else out,
                                      want.view(np.uint8) if biased_out else want)
        # the plain path of the same plan (conv_planned) takes the int64 mode too
        x = rng.integers(-128, 128, size=x_shape, dtype=np.int8)
        assert np.array_equal(K.conv_planned(x, plan, w.shape, p), naive_conv(x, w, b, m, s, p, "single"))
    assert seen == {"conv", "depthwise"}
    rng = np.random.default_rng(5)
    w = rng.integers(-127, 128, size=(24, 40), dtype=np.int8)
    b = rng.integers(-5000, 5000, size=24).astype(np.int32)
    m, s = quantize_multipliers(rng.uniform(2e-8, 4e-7, size=24))
    p = {"x_zp": 3, "y_zp": -2, "act_min": -128, "act_max": 127}
    plan = K.fc_plan(w, b, m, s, p, "single")
    assert plan.requant.mode == "int64"
    x = rng.integers(-128, 128, size=(5, 40), dtype=np.int8)
    acc = (x.astype(np.int64) - 3) @ w.astype(np.int64).T
    want = _single_rounding_exact(acc, b, m, s, p)
    out = np.empty((5, 24), np.int8)
    K.fc_runner(plan, x.shape, 1, biased_out=biased_out)(x, out)
    assert np.array_equal(out.view(np.uint8).astype(np.int64) - 128 if biased_out else out, want)
    assert np.array_equal(K.fc_planned(x, plan), want)
