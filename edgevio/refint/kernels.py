"""One plain numpy function per integer step op (see edgevio/lower/program.py for semantics).

Arrays carry samples on the first axis. Accumulation uses float64 BLAS on int8-valued
operands: every product and partial sum is an integer below 2^53, so the result is exact;
the lowering bounds |acc| so this holds. Requantization is the exact integer arithmetic of
edgevio.refint.arith.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from edgevio.refint.arith import multiply_by_quantized_multiplier as requant


def _clamp8(v: np.ndarray, lo: int = -128, hi: int = 127) -> np.ndarray:
    return np.clip(v, lo, hi).astype(np.int8)


def _windows(xp: np.ndarray, kernel, strides, dilations) -> np.ndarray:
    """(N, C, Hp, Wp) -> (N, C, Ho, Wo, kh, kw) views of the receptive fields."""
    kh, kw = kernel
    sh, sw = strides
    dh, dw = dilations
    span_h, span_w = dh * (kh - 1) + 1, dw * (kw - 1) + 1
    win = sliding_window_view(xp, (span_h, span_w), axis=(2, 3))
    return win[:, :, ::sh, ::sw, ::dh, ::dw]


def _pad4(x: np.ndarray, pads, value) -> np.ndarray:
    top, left, bottom, right = pads
    if not any(pads):
        return x
    return np.pad(x, ((0, 0), (0, 0), (top, bottom), (left, right)), constant_values=value)


def conv(x, weight, bias, multiplier, shift, p, rounding):
    """x (N, C, H, W) int8 -> (N, Co, Ho, Wo) int8; grouped/depthwise via the group axis."""
    n, c = x.shape[:2]
    co, cg, kh, kw = weight.shape
    g = p["groups"]
    xf = _pad4(x.astype(np.float64) - p["x_zp"], p["pads"], 0.0)
    win = _windows(xf, (kh, kw), p["strides"], p["dilations"])  # N C Ho Wo kh kw
    ho, wo = win.shape[2], win.shape[3]
    win = win.reshape(n, g, cg, ho, wo, kh, kw)
    wf = weight.astype(np.float64).reshape(g, co // g, cg, kh, kw)
    if cg == 1 and kh * kw <= 16:
        # depthwise: one input channel per group; a sum of products beats einsum's overheads
        acc = np.einsum("nghwij,goij->ngohw", win[:, :, 0], wf[:, :, 0], optimize=True)
    else:
        acc = np.einsum("ngchwij,gocij->ngohw", win, wf, optimize=True)
    acc = acc.reshape(n, co, ho, wo).astype(np.int64) + bias.astype(np.int64)[None, :, None, None]
    y = requant(acc, multiplier[None, :, None, None], shift[None, :, None, None], rounding)
    return _clamp8(y + p["y_zp"], p["act_min"], p["act_max"])


def fc(x, weight, bias, multiplier, shift, p, rounding):
    """x (..., K) -> (..., N): rows are all leading dimensions."""
    acc = (x.astype(np.float64) - p["x_zp"]) @ weight.astype(np.float64).T
    acc = acc.astype(np.int64) + bias.astype(np.int64)
    y = requant(acc, multiplier, shift, rounding)
    return _clamp8(y + p["y_zp"], p["act_min"], p["act_max"])


def add_sub(a, b, p, rounding, subtract=False):
    ls = p["left_shift"]
    sa = requant((a.astype(np.int64) - p["a_zp"]) << ls, p["a_mult"], p["a_shift"], rounding)
    sb = requant((b.astype(np.int64) - p["b_zp"]) << ls, p["b_mult"], p["b_shift"], rounding)
    raw = sa - sb if subtract else sa + sb
    y = requant(raw, p["y_mult"], p["y_shift"], rounding)
    return _clamp8(y + p["y_zp"], p["act_min"], p["act_max"])


def mul(a, b, p, rounding):
    prod = (a.astype(np.int64) - p["a_zp"]) * (b.astype(np.int64) - p["b_zp"])
    y = requant(prod << p["left_shift"], p["y_mult"], p["y_shift"], rounding)
    return _clamp8(y + p["y_zp"], p["act_min"], p["act_max"])


def requantize(x, zp_in, zp_out, mult, shift, rounding, left_shift=0):
    y = requant((x.astype(np.int64) - zp_in) << left_shift, mult, shift, rounding)
    return _clamp8(y + zp_out)


def concat(xs, p, rounding):
    parts = []
    n = max(x.shape[0] for x in xs if x.ndim == xs[0].ndim)
    # a const input has batch 1: repeat it for every sample
    xs = [np.broadcast_to(x, (n,) + x.shape[1:]) if x.shape[0] == 1 else x for x in xs]
    for x, q in zip(xs, p["inputs"]):
        parts.append(x if q["identity"] else requantize(x, q["zp"], p["y_zp"], q["mult"], q["shift"], rounding, p["left_shift"]))
    return np.concatenate(parts, axis=p["axis"])


def lut(x, table):
    return table[x.astype(np.int16) + 128]


def maxpool(x, p):
    xp = _pad4(x, p["pads"], -128)
    # padded taps hold -128, the int8 minimum, so they never win unless every tap is padding
    win = _windows(xp, p["kernel"], p["strides"], p["dilations"])
    return win.max(axis=(4, 5)).astype(np.int8)


def avgpool(x, multiplier, shift, p, rounding):
    kh, kw = p["kernel"]
    xs = _pad4(x.astype(np.float64) - p["x_zp"], p["pads"], 0.0)
    win = _windows(xs, (kh, kw), p["strides"], (1, 1))
    total = win.sum(axis=(4, 5)).astype(np.int64)
    if p["count_include_pad"] or not any(p["pads"]):
        count = np.full(total.shape[2:], kh * kw, dtype=np.int64)
    else:
        ones = _pad4(np.ones((1, 1) + x.shape[2:]), p["pads"], 0.0)
        count = _windows(ones, (kh, kw), p["strides"], (1, 1)).sum(axis=(4, 5))[0, 0].astype(np.int64)
    y = requant(total << p["left_shift"], multiplier[count], shift[count], rounding)
    return _clamp8(y + p["y_zp"])


def softmax(x, exp_table, p, rounding):
    axis = p["axis"]
    d = x.max(axis=axis, keepdims=True).astype(np.int64) - x.astype(np.int64)
    e = exp_table[d].astype(np.int64)
    s = e.sum(axis=axis, keepdims=True)
    prob = (e * (1 << 15) + s // 2) // s
    y = requant(prob << p["left_shift"], p["y_mult"], p["y_shift"], rounding)
    return _clamp8(y + p["y_zp"])


def pad(x, p):
    rank = x.ndim
    pads = p["pads"]
    width = [(pads[i], pads[i + rank]) for i in range(rank)]
    return np.pad(x, width, constant_values=p["value"]).astype(np.int8)


def slice_(x, p):
    idx = tuple(slice(s, e, st) for s, e, st in zip(p["starts"], p["ends"], p["steps"]))
    return np.ascontiguousarray(x[idx])
