"""One plain numpy function per integer step op (see edgevio/lower/program.py for semantics).

Arrays carry samples on the first axis. Accumulation uses float32 or float64 BLAS on
int8-valued operands: every product and partial sum is an integer below 2^24 (float32, see
_gemm_dtype) or 2^53 (float64), so the result is exact; the lowering bounds |acc| so this
holds. Requantization is the exact integer arithmetic of edgevio.refint.arith.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from edgevio.refint import blas
from edgevio.refint import tflite_softmax
from edgevio.refint.arith import FLOAT_EXACT_BOUND, double_rounding_float, float_path_ok, requant_float
from edgevio.refint.arith import multiply_by_quantized_multiplier as requant
from edgevio.refint.arith import rounding_divide_by_pot, srdhm


def _rq(v: np.ndarray, multiplier, shift, rounding: str, left_shift: int = 0) -> np.ndarray:
    """Requantize integer-valued v << left_shift: the exact float64 path when it applies
    (fast, vectorized), else the int64 transcription. Both give identical values."""
    if v.dtype.kind == "f" and float_path_ok(v, shift, rounding):
        return requant_float(v, multiplier, shift, rounding, left_shift)
    return requant(v.astype(np.int64) << left_shift, multiplier, shift, rounding)


_WORK = threading.local()
_SCRATCH_MAX = 1 << 26  # bytes


def _scratch(tag: str, shape, dtype) -> np.ndarray:
    """A reusable per-thread buffer for one of a kernel's temporaries, never a returned array.

    A fresh large array costs a page fault per 4 KiB (the allocator maps and unmaps it each
    time): measured, as much time as the arithmetic on it. Distinct tags for temporaries that
    are alive at the same time. The view of each (shape, dtype) is kept too: building it
    costs a few microseconds, as much as a small tensor's whole arithmetic.
    """
    views = getattr(_WORK, "views", None)
    if views is None:
        views = _WORK.views = {}
        _WORK.bufs = {}
    key = (tag, shape, dtype)
    view = views.get(key)
    if view is not None:
        return view
    nbytes = math.prod(shape) * np.dtype(dtype).itemsize
    if nbytes > _SCRATCH_MAX:  # not kept: a huge batch must not pin its memory
        return np.empty(shape, dtype=dtype)
    buf = _WORK.bufs.get(tag)
    if buf is None or buf.size < nbytes:
        buf = _WORK.bufs[tag] = np.empty(max(nbytes, 1), dtype=np.uint8)
        for k in [k for k in views if k[0] == tag]:  # views of the old, smaller buffer
            del views[k]
    if len(views) > 4096:  # bounded: shapes vary with the batch size
        views.clear()
    view = views[key] = buf[:nbytes].view(dtype).reshape(shape)
    return view


# np.clip's own ufunc: the np.clip wrapper costs ~4 us a call, as much as clipping a
# 16k-element array
try:
    from numpy._core.umath import clip as _clip
except ImportError:  # numpy < 2
    _clip = np.clip


def _clamp8(v: np.ndarray, lo: int = -128, hi: int = 127) -> np.ndarray:
    """Clamp to [lo, hi] and narrow: to int8, or to int16 for a range past int8's (the
    act_min/act_max of a step writing an int16 tensor, see program.py)."""
    return np.clip(v, lo, hi).astype(np.int8 if -128 <= lo and hi <= 127 else np.int16)


def _wide(p) -> bool:
    """Whether a step's clamp range is int16's (it writes an int16 tensor)."""
    return int(p.get("act_min", -128)) < -128 or int(p.get("act_max", 127)) > 127


def _out_size(xp: np.ndarray, kernel, strides, dilations) -> tuple[int, int]:
    return tuple((xp.shape[2 + a] - dilations[a] * (kernel[a] - 1) - 1) // strides[a] + 1 for a in range(2))


def _tap(xp: np.ndarray, i: int, j: int, out_hw, strides, dilations) -> np.ndarray:
    """The (N, C, Ho, Wo) strided view of padded input xp that kernel tap (i, j) reads."""
    (ho, wo), (sh, sw), (dh, dw) = out_hw, strides, dilations
    return xp[:, :, i * dh:i * dh + sh * (ho - 1) + 1:sh, j * dw:j * dw + sw * (wo - 1) + 1:sw]


class _Taps:
    """Views of the padded input read by each kernel tap, for sums/maxima over taps.

    At stride 1 the views are offsets into the flattened (H*W) plane, so each numpy pass
    runs over long contiguous rows rather than W-wide ones (several times faster); the
    columns past the right edge are computed and dropped in finish().
    """

    def __init__(self, xp: np.ndarray, kernel, strides, dilations):
        self.kernel, self.strides, self.dilations = tuple(kernel), tuple(strides), tuple(dilations)
        self.out_hw = _out_size(xp, kernel, strides, dilations)
        self.n, self.c, self.hp, self.wp = xp.shape
        self.flat = self.strides == (1, 1)
        if self.flat:
            ho, wo = self.out_hw
            self.src = np.ascontiguousarray(xp).reshape(self.n, self.c, self.hp * self.wp)
            self.length = (ho - 1) * self.wp + wo
        else:
            self.src = xp

    def __iter__(self):
        kh, kw = self.kernel
        dh, dw = self.dilations
        for i in range(kh):
            for j in range(kw):
                if self.flat:
                    off = i * dh * self.wp + j * dw
                    yield i, j, self.src[:, :, off:off + self.length]
                else:
                    yield i, j, _tap(self.src, i, j, self.out_hw, self.strides, self.dilations)

    def finish(self, acc: np.ndarray) -> np.ndarray:
        if not self.flat:
            return acc
        ho, wo = self.out_hw
        full = np.pad(acc, ((0, 0), (0, 0), (0, self.wp - wo))) if self.wp > wo else acc
        return full.reshape(self.n, self.c, ho, self.wp)[:, :, :, :wo]


def _pad4(x: np.ndarray, pads, value, tag: str | None = None) -> np.ndarray:
    """x with H/W padding `value`; into the scratch buffer `tag` if given (a temporary)."""
    top, left, bottom, right = pads
    if not any(pads):
        return x
    if tag is None:
        return np.pad(x, ((0, 0), (0, 0), (top, bottom), (left, right)), constant_values=value)
    n, c, h, w = x.shape
    xp = _scratch(tag, (n, c, h + top + bottom, w + left + right), x.dtype)
    xp.fill(value)
    xp[:, :, top:top + h, left:left + w] = x
    return xp


class _Requant:
    """Per-channel requantization of integer accumulators (bias not yet added) to int8.

    Channel vectors are reshaped to `shape`; the constants are computed once, at creation.
    acc is float32 or float64, integer valued; `bound` (one value, or one per channel)
    bounds |acc|, |bias| and |acc + bias|. Single rounding takes a fused float64 path,
    exact for the same reasons as arith.requant_float: floor(acc*f + (bias*f + 1/2)) with
    f = M * 2^-t, every term an exactly representable dyadic rational. Double rounding
    without a left shift takes it too (mode "fused_double", see _fuse_double), with one
    masked correction. Otherwise the general exact path (_rq).
    """

    def __init__(self, bias, multiplier, shift, p, rounding, bound, shape):
        self.y_zp, self.act_min, self.act_max = int(p["y_zp"]), int(p["act_min"]), int(p["act_max"])
        self.dtype = np.int16 if _wide(p) else np.int8
        t = 31 - shift.astype(np.int64)
        t_max = int(t.max(initial=0))
        self.mode = "int"
        bound_max = int(np.max(bound)) if np.size(bound) else 0
        if self.dtype == np.int16:  # int16 output (a graph output head): the general exact path
            self.bias = bias.astype(np.float64).reshape(shape)
            self.multiplier, self.shift, self.rounding = multiplier.reshape(shape), shift.reshape(shape), rounding
            return
        if rounding == "double" and int(shift.max(initial=0)) <= 0 and self._fuse_double(bias, multiplier, shift, bound, shape):
            return
        if rounding == "double" and int(shift.max(initial=0)) <= 0 and bound_max < FLOAT_EXACT_BOUND:
            # arith.requant_float's double-rounding path with its constants computed once:
            # exact for |acc + bias| < 2^21 and no left shift (see arith)
            self.mode = "double"
            self.bias = bias.astype(np.float64).reshape(shape)
            self.c1 = (multiplier.astype(np.float64) * 2.0 ** -31).reshape(shape)
            self.c2 = np.exp2(shift.astype(np.float64)).reshape(shape)
            return
        if rounding != "single" or t_max > 52:
            if rounding != "single" or not self._fuse_int64(bias, multiplier, t, bound, shape):
                self.bias = bias.astype(np.float64).reshape(shape)
                self.multiplier, self.shift, self.rounding = multiplier.reshape(shape), shift.reshape(shape), rounding
            return
        self.f = (multiplier.astype(np.float64) * np.exp2(-t.astype(np.float64))).reshape(shape)
        off = self.y_zp + 128
        # Every value is a multiple of 2^-t (t >= 1), so it is exact while its magnitude in
        # those units is below 2^53: at most bound*M + 2^(t-1) + |off|*2^t per channel
        # (Python integers, no overflow). Folding y_zp + 128 into the constant, then clip and
        # the float -> uint8 cast (truncation, = floor on values >= 0) do the floor:
        # floor(clip(v, lo, hi)) equals clip(floor(v), lo, hi) for integer lo, hi, and
        # uint8 k ^ 0x80 is int8 k - 128.
        bounds = np.broadcast_to(np.asarray(bound, dtype=np.int64), multiplier.shape).ravel().tolist()
        mts = list(zip(bounds, multiplier.astype(np.int64).ravel().tolist(), t.ravel().tolist()))
        if all(b * m + (1 << (tc - 1)) + abs(off) * (1 << tc) < (1 << 53) for b, m, tc in mts):
            self.mode = "fused"
            self.c = bias.astype(np.float64).reshape(shape) * self.f + (0.5 + off)
        elif all(b * m + (1 << (tc - 1)) < (1 << 53) for b, m, tc in mts):  # the same, no fold
            self.mode = "floor"
            self.c = bias.astype(np.float64).reshape(shape) * self.f + 0.5
        elif not self._fuse_int64(bias, multiplier, t, bound, shape):
            self.mode = "int"
            self.bias = bias.astype(np.float64).reshape(shape)
            self.multiplier, self.shift, self.rounding = multiplier.reshape(shape), shift.reshape(shape), rounding

    def _fuse_int64(self, bias, multiplier, t, bound, shape) -> bool:
        """Set up mode "int64" (single rounding) if it is exact for these channels; say whether it is.

        Single rounding is y = (a M + 2^(t-1)) >> t with a = acc + bias and t = 31 - shift,
        an arithmetic (floor) shift. Adding a multiple of 2^t commutes with it, so with the
        offset y_zp + 128 and the bias folded into one constant per channel,
            y + y_zp + 128 = (acc M + (bias M + 2^(t-1) + (y_zp + 128) 2^t)) >> t,
        all in int64: exact while every intermediate's magnitude, at most
        bound M + 2^(t-1) + |y_zp + 128| 2^t, stays below 2^63 (checked per channel, Python
        integers). Where the offset's term does not fit, it is added after the shift instead
        (one more pass), which needs only bound M + 2^(t-1) below 2^63. This is the path for the shifts (t > 52) or products past 2^53 that
        float64 cannot carry exactly. Where shift > 0 the reference saturates the result to
        int32 before adding y_zp, which the int8 clamp makes no difference to. Then clip and the narrowing cast, as "fused"."""
        off = self.y_zp + 128
        ts = t.ravel().tolist()
        bounds = np.broadcast_to(np.asarray(bound, dtype=np.int64), multiplier.shape).ravel().tolist()
        ms = multiplier.astype(np.int64).ravel().tolist()
        biases = np.broadcast_to(bias.astype(np.int64), multiplier.shape).ravel().tolist()
        if any(tc < 1 or tc > 62 or b * m + (1 << (tc - 1)) >= (1 << 63) for b, m, tc in zip(bounds, ms, ts)):
            return False
        fold = all(b * m + (1 << (tc - 1)) + abs(off) * (1 << tc) < (1 << 63) for b, m, tc in zip(bounds, ms, ts))
        consts = [bias_c * m + (1 << (tc - 1)) + (off << tc if fold else 0) for m, tc, bias_c in zip(ms, ts, biases)]
        self.off64 = None if fold else np.int64(off)  # the offset, when added after the shift
        self.mode = "int64"
        self.m64 = multiplier.astype(np.int64).reshape(shape)
        self.c64 = np.array(consts, dtype=np.int64).reshape(shape)
        self.t64 = np.int64(ts[0]) if len(set(ts)) == 1 else t.astype(np.int64).reshape(shape)
        return True

    def int64_epilogue(self, acc_shape):
        """Mode "int64": `run(acc, y)` writing the biased bits y + 128 (uint8) of accumulators
        acc of acc_shape into y, its int64 buffer made once (a bound runner's epilogue)."""
        a = np.empty(acc_shape, np.int64)
        m, c, t, off = self.m64, self.c64, self.t64, self.off64
        lo, hi = np.int64(self.act_min + 128), np.int64(self.act_max + 128)
        multiply, add, right_shift, clip = np.multiply, np.add, np.right_shift, _clip

        def run(acc: np.ndarray, y: np.ndarray) -> None:
            a[...] = acc  # an integer-valued float32 / float64 accumulator: exact
            multiply(a, m, a)
            add(a, c, a)
            right_shift(a, t, a)
            if off is not None:
                add(a, off, a)
            clip(a, lo, hi, a)
            y[...] = a  # in [0, 255] after the clip
        return run

    def _fuse_double(self, bias, multiplier, shift, bound, shape) -> bool:
        """Set up mode "fused_double" if it is exact for these channels; say whether it is.

        With t = (acc + bias) * M and right shift s = -shift >= 0, TFLite's double rounding
        RoundingDivideByPOT(SRDHM(acc + bias, M), s) is one floor:
            SRDHM = floor((t + 2^30) / 2^31)   (its truncating division with the nudge
                                                 1 - 2^30 below 0 is this floor, both signs)
            RDBPOT(h, s) = floor((h + 2^(s-1) - [h < 0]) / 2^s)   (s >= 1; h itself if s = 0)
        and floor((floor(a / m) + k) / n) = floor((a + k m) / (m n)) for integers, so with
        v = (t + 2^30 + 2^(30+s)) / 2^(31+s) and e = 2^-s (0 if s = 0):
            y = floor(v - e [v < 1/2])           (t < -2^30 exactly when v < 1/2)
        The jump needs no mask: floor(v) = floor(v - e) = 0 on [e, 1), so a ramp of slope 1
        anywhere there gives the same floors: y = floor(g), g = v - e + clip(v - e - d, 0, e),
        0 <= d <= 1 - 2e. The truncating cast needs the offset y_zp + 128 (as in "fused"):
        with a = (y_zp + 128 - d) / 2 folded into the constant, u = v - e + a and
        g + y_zp + 128 = u + clip(u, a + d, a + d + e); d = 0 for an even offset, 1 - 2e for
        an odd one, so a stays a multiple of 2^-s. Every value is a multiple of 2^-(31+s):
        exact while each magnitude in those units stays below 2^53, checked per channel
        (Python integers)."""
        off = self.y_zp + 128
        s = (-shift.astype(np.int64)).ravel().tolist()
        bounds = np.broadcast_to(np.asarray(bound, dtype=np.int64), multiplier.shape).ravel().tolist()
        ms = multiplier.astype(np.int64).ravel().tolist()
        biases = np.broadcast_to(bias.astype(np.int64), multiplier.shape).ravel().tolist()
        f, c, lo, hi = [], [], [], []
        for b, m, sc, bias_c in zip(bounds, ms, s, biases):
            k = (1 << 30) + ((1 << (30 + sc)) if sc >= 1 else 0)
            # |u + clip(u, ...)| <= (b m + k) / D + 2 e + off, in units of 1 / D (D = 2^(31+s))
            if sc > 60 or b * m + k + (1 << 32) + abs(off) * (1 << (31 + sc)) >= (1 << 53):
                return False
            scale = 2.0 ** -(31 + sc)
            e = 2.0 ** -sc if sc >= 1 else 0.0
            d = 0.0 if off % 2 == 0 else 1.0 - 2 * e
            a = (off - d) / 2
            f.append(m * scale)
            c.append(float(bias_c * m + k) * scale - e + a)
            lo.append(a + d)
            hi.append(a + d + e)
        self.mode = "fused_double"
        self.f, self.c = (np.array(v, dtype=np.float64).reshape(shape) for v in (f, c))
        self.ramp = tuple(np.float64(v[0]) if len(set(v)) == 1 else np.array(v, dtype=np.float64).reshape(shape)
                          for v in (lo, hi))
        return True

    def _tiles(self, shape):
        """f, c and the ramp's bounds (mode fused_double, else None) broadcast to a whole
        accumulator of `shape` when the channel axis is last (fc): numpy is ~1.5-2x slower
        broadcasting a short row over many rows than reading a full array. Kept per shape,
        small ones only."""
        ramp = getattr(self, "ramp", None)
        if len(shape) < 2 or self.f.ndim != 1 or math.prod(shape) > (1 << 17):
            return self.f, self.c, ramp
        tiles = self.__dict__.setdefault("tiles", {})
        triple = tiles.get(shape)
        if triple is None:
            if len(tiles) >= 4:  # a few batch sizes: each can take 3 MiB
                tiles.clear()

            def tile(v):
                return v if np.ndim(v) == 0 else np.ascontiguousarray(np.broadcast_to(v, shape))
            triple = tiles[shape] = (tile(self.f), tile(self.c), None if ramp is None else tuple(map(tile, ramp)))
        return triple

    def __call__(self, acc: np.ndarray, out: np.ndarray | None = None, u: np.ndarray | None = None,
                 tiles: tuple | None = None) -> np.ndarray:
        """int8 result of acc, written into `out` (an int8 array of acc's shape) if given.
        u (a float64 temporary of acc's shape) and tiles (this shape's _tiles) may be passed
        by a caller that keeps them: looking them up costs as much as a small layer's work."""
        if self.mode == "int":
            y = _rq(acc.astype(np.float64) + self.bias, self.multiplier, self.shift, self.rounding)
            y = _clamp8(y + self.y_zp, self.act_min, self.act_max)
        elif self.mode == "int64":
            a = _scratch("requant64", acc.shape, np.int64)
            a[...] = acc
            np.multiply(a, self.m64, out=a)
            np.add(a, self.c64, out=a)
            np.right_shift(a, self.t64, out=a)
            if self.off64 is not None:
                np.add(a, self.off64, out=a)
            _clip(a, self.act_min + 128, self.act_max + 128, out=a)
            y = (np.empty(acc.shape, dtype=np.int8) if out is None else out).view(np.uint8)
            y[...] = a
            y ^= 0x80
            return y.view(np.int8)
        elif self.mode == "double":
            u = np.add(acc, self.bias, dtype=np.float64)
            u *= self.c1
            y = _clamp8(double_rounding_float(u, self.c2) + self.y_zp, self.act_min, self.act_max)
        else:
            u = _scratch("requant", acc.shape, np.float64) if u is None else u
            f, c, ramp = self._tiles(acc.shape) if tiles is None else tiles
            np.multiply(acc, f, out=u)  # a float32 acc is widened exactly first
            np.add(u, c, out=u)
            if ramp is not None:  # fused_double: u + clip(u, a, a + e), see _fuse_double
                r = _scratch("requant_ramp", acc.shape, np.float64)
                _clip(u, ramp[0], ramp[1], out=r)
                np.add(u, r, out=u)
            if self.mode != "floor":
                # clip in float64, then the truncating cast to uint8
                y = (np.empty(acc.shape, dtype=np.int8) if out is None else out).view(np.uint8)
                _clip(u, self.act_min + 128, self.act_max + 128, out=u)
                y[...] = u  # the truncating cast (assignment casts unsafely)
                y ^= 0x80
                return y.view(np.int8)
            np.floor(u, out=u)
            u += self.y_zp
            np.clip(u, self.act_min, self.act_max, out=u)
            y = u.astype(np.int8)
        if out is None:
            return y
        out[...] = y
        return out


def _requant_acc(acc, bias, multiplier, shift, p, rounding, bound, shape):
    """int8 output of accumulators acc (bias not yet added): see _Requant."""
    return _Requant(bias, multiplier, shift, p, rounding, bound, shape)(acc)


def _acc_bounds(weight, bias, x_zp, x_max: int = 128) -> np.ndarray:
    """Per output channel, a bound on |acc| of any input with |x| <= x_max (128: int8; 255:
    uint8, the biased form of fc_runner): on the zp-folded GEMM's raw sum x w (x_max sum|w|),
    on the folded bias (|bias| + |zp| sum|w|), and on the true accumulator bias + sum (x - zp) w
    (|x - zp| <= x_max + |zp|): (x_max + |zp|) sum|w| + |bias|."""
    wsum = np.abs(weight.astype(np.int64)).reshape(weight.shape[0], -1).sum(axis=1)
    return wsum * (x_max + abs(int(x_zp))) + np.abs(bias.astype(np.int64))


def _gemm_dtype(weight, x_max: int = 128) -> type:
    """float32 when a product of raw inputs (|x| <= x_max) with `weight` is exact in float32,
    else float64.

    Every product x*w and every partial sum, in whatever order (and with whatever FMA use)
    BLAS picks, is an integer of magnitude <= x_max * max_row sum|w|; below 2^24 all of them
    are exactly representable in float32, so each float32 operation is exact. float64 is
    exact up to 2^53, which the lowering guarantees for every accumulator.
    """
    wsum = np.abs(weight.astype(np.int64)).reshape(weight.shape[0], -1).sum(axis=1)
    return np.float32 if x_max * int(wsum.max(initial=0)) < (1 << 24) else np.float64


class _Gemm:
    """A conv/fc step's constants, prepared once: the weight matrix in the exact product dtype
    (see _gemm_dtype) and the requantization with x_zp folded into the bias."""

    def __init__(self, weight, bias, multiplier, shift, p, rounding, groups, shape, x_max=128):
        co = weight.shape[0]
        zp = p["x_zp"]
        self.dtype = _gemm_dtype(weight, x_max)
        self.orientation: dict = {}  # product shape -> "normal" / "transposed", see _product
        self.small = threading.local()  # per-thread buffers of _fc_small
        self.blas_threads: dict = {}  # (shape, budget) -> BLAS threads, see _fc_threads
        if groups is None:  # fc: x (rows, K) @ weight.T
            self.wmat = weight.astype(self.dtype).T
        else:  # conv: (G, Co/G, C/G * taps)
            self.wmat = weight.reshape(groups, co // groups, -1).astype(self.dtype)
        # sum (x - zp) w = sum x w - zp sum w; conv padding holds zp and so contributes 0
        folded = bias.astype(np.int64) - zp * weight.astype(np.int64).reshape(co, -1).sum(axis=1)
        self.requant = _Requant(folded, multiplier, shift, p, rounding, _acc_bounds(weight, bias, zp, x_max), shape)


_GEMMS: dict = {}


def _gemm(weight, bias, multiplier, shift, p, rounding, groups, shape, x_max=128) -> _Gemm:
    """The cached _Gemm of these constants, keyed by their contents (not their identity, so
    an array changed in place is never served stale constants)."""
    key = (rounding, groups, shape, p["x_zp"], p["y_zp"], p["act_min"], p["act_max"], x_max) + tuple(
        (a.dtype.str, a.shape, a.tobytes()) for a in (weight, bias, multiplier, shift))
    plan = _GEMMS.get(key)
    if plan is None:
        if len(_GEMMS) > 256:
            _GEMMS.clear()
        plan = _GEMMS[key] = _Gemm(weight, bias, multiplier, shift, p, rounding, groups, shape, x_max)
    return plan


def _im2col(xp: np.ndarray, kernel, strides, dilations, dtype):
    """Channel-major (C, taps, N, L) columns of padded input xp, the (Ho, Wo) output, the pitch.

    Output position (r, q) of a sample is column r * pitch + q. At stride 1 the columns are
    offsets into the flattened (H*W) plane (pitch = padded width): each copy runs over long
    contiguous rows, several times faster than W-wide ones; the columns past the right edge
    are computed and dropped by _uncol. Channel-major columns make each group's product one
    large GEMM (or, depthwise, one GEMV per channel) instead of one small GEMM per sample.
    """
    n, c, hp, wp = xp.shape
    (kh, kw), (dh, dw) = kernel, dilations
    ho, wo = _out_size(xp, kernel, strides, dilations)
    if tuple(strides) == (1, 1):
        src = xp.reshape(n, c, hp * wp).transpose(1, 0, 2)
        if (kh, kw) == (1, 1):
            cols = _scratch("cols", (c, 1, n, hp * wp), dtype)
            cols[:, 0] = src
            return cols, (ho, wo), wp
        length = (ho - 1) * wp + wo
        cols = _scratch("cols", (c, kh * kw, n, length), dtype)
        for i in range(kh):
            for j in range(kw):
                off = i * dh * wp + j * dw
                cols[:, i * kw + j] = src[:, :, off:off + length]
        return cols, (ho, wo), wp
    cols = _scratch("cols", (c, kh, kw, n, ho, wo), dtype)
    xt = xp.transpose(1, 0, 2, 3)
    for i in range(kh):
        for j in range(kw):
            cols[:, i, j] = _tap(xt, i, j, (ho, wo), strides, dilations)
    return cols.reshape(c, kh * kw, n, ho * wo), (ho, wo), wo


def _uncol(y: np.ndarray, out_hw, pitch: int, copy: bool = False) -> np.ndarray:
    """(N, Co, L) values at columns r * pitch + q -> (N, Co, Ho, Wo), a fresh array if copy."""
    n, co, length = y.shape
    ho, wo = out_hw
    if pitch == wo and length == ho * wo:
        return np.array(y).reshape(n, co, ho, wo) if copy else y.reshape(n, co, ho, wo)
    full = np.empty((n, co, ho * pitch), dtype=y.dtype)
    full[:, :, :length] = y
    return full.reshape(n, co, ho, pitch)[:, :, :, :wo]


def _product(plan: _Gemm, cols: np.ndarray) -> np.ndarray:
    """plan.wmat (G, O, K) @ cols (G, K, M) into scratch, in the faster of two orientations.

    OpenBLAS is up to 2x faster on some of these shapes computing the transposed product
    cols^T @ wmat^T (then transposed back), slower on others: the first call for a given
    shape times both and remembers the winner. Both are exact (see _gemm_dtype), so the
    choice never changes a value.
    """
    acc = _scratch("acc", plan.wmat.shape[:2] + cols.shape[2:], plan.dtype)

    def normal():
        np.matmul(plan.wmat, cols, out=acc)

    def transposed():
        acc_t = _scratch("acc_t", (cols.shape[0], cols.shape[2], plan.wmat.shape[1]), plan.dtype)
        np.matmul(cols.transpose(0, 2, 1), plan.wmat.transpose(0, 2, 1), out=acc_t)
        acc[...] = acc_t.transpose(0, 2, 1)

    key = cols.shape
    choice = plan.orientation.get(key)
    if choice is None:
        times = {}
        for f in (normal, transposed, normal, transposed):
            start = time.perf_counter()
            f()
            times[f] = min(times.get(f, np.inf), time.perf_counter() - start)
        choice = plan.orientation[key] = min(times, key=times.get).__name__
    (normal if choice == "normal" else transposed)()
    return acc


def conv(x, weight, bias, multiplier, shift, p, rounding):
    """x (N, C, H, W) int8 -> (N, Co, Ho, Wo) int8; grouped/depthwise via the group axis."""
    return conv_planned(x, conv_plan(weight, bias, multiplier, shift, p, rounding), weight.shape, p)


def conv_plan(weight, bias, multiplier, shift, p, rounding) -> _Gemm:
    """The prepared constants of a conv step (for conv_planned)."""
    return _gemm(weight, bias, multiplier, shift, p, rounding, p["groups"], (weight.shape[0], 1, 1))


def conv_planned(x, plan: _Gemm, weight_shape, p):
    """conv() with its constants prepared by conv_plan.

    One product per group over all samples: weight (G, Co/G, K) @ columns (G, K, N*L),
    K = C/G * taps, then the requantization on the channel-major (Co, N, L) result.
    """
    n = x.shape[0]
    co = weight_shape[0]
    g = p["groups"]
    xp = _pad4(x, p["pads"], p["x_zp"], tag="pad")
    if tuple(weight_shape[2:]) == xp.shape[2:] and tuple(p["dilations"]) == (1, 1):
        return _whole_plane(xp, plan, co, g)
    if weight_shape[1] == 1 and g == co and tuple(p["strides"]) == (1, 1):
        return _depthwise_stride1(xp, plan, weight_shape[2:], p["dilations"])
    cols, out_hw, pitch = _im2col(xp, weight_shape[2:], p["strides"], p["dilations"], plan.dtype)
    length = cols.shape[-1]
    acc = _product(plan, cols.reshape(g, -1, n * length))
    y = plan.requant(acc.reshape(co, n, length), out=_scratch("y", (co, n, length), plan.requant.dtype))
    return _uncol(y.transpose(1, 0, 2), out_hw, pitch, copy=True)


def _bound_requant(rq, shape):
    """run(acc, y): the requantized values of the accumulators `acc` (of `shape`), biased
    (y + 128), into the uint8 array y, with the buffers made once: the int64 epilogue, or
    the fused float modes as _Requant.__call__ computes them (the conv runners' epilogue)."""
    if rq.mode == "int64":
        return rq.int64_epilogue(shape)
    f, cst, ramp = rq._tiles(shape)
    u = np.empty(shape, np.float64)
    r = np.empty(shape, np.float64) if ramp is not None else None
    lo, hi = np.float64(rq.act_min + 128), np.float64(rq.act_max + 128)

    def run(acc: np.ndarray, y: np.ndarray) -> None:
        np.multiply(acc, f, u)
        np.add(u, cst, u)
        if r is not None:
            _clip(u, ramp[0], ramp[1], r)
            np.add(u, r, u)
        _clip(u, lo, hi, u)
        y[...] = u
    return run


def conv_runner(plan: _Gemm, weight_shape, p, x_shape, biased_out: bool = False):
    """`run(x, out)`: conv_planned of an int8 x (any shape of x_shape's size; p["x_shape4"]
    is its 4-D view) into the int8 array `out` of the (N, Co, Ho, Wo) result, with every
    buffer and view bound once (as fc_runner does for fc): for the im2col path (not a
    depthwise stride-1 conv, not a whole-plane window) at stride 1 in a fused requantization
    mode, else None. The same numpy operations as conv_planned, in the same order, so the
    same values; biased_out leaves the result's bits as y + 128 (see fc_runner)."""
    n = x_shape[0]
    _, c, h, w = p["x_shape4"]
    co, g = weight_shape[0], p["groups"]
    kh, kw = weight_shape[2:]
    (dh, dw), rq = p["dilations"], plan.requant
    top, left, bottom, right = p["pads"]
    hp, wp = h + top + bottom, w + left + right
    if (rq.mode not in _BINDABLE or tuple(p["strides"]) != (1, 1) or (kh, kw) == (hp, wp)
            or (weight_shape[1] == 1 and g == co)):
        return None
    ho, wo = hp - dh * (kh - 1), wp - dw * (kw - 1)
    length = hp * wp if (kh, kw) == (1, 1) else (ho - 1) * wp + wo
    padded = np.full((n, c, hp, wp), p["x_zp"], np.int8) if any(p["pads"]) else None
    inner = None if padded is None else padded[:, :, top:top + h, left:left + w]
    cols = np.zeros((c, kh * kw, n, length), plan.dtype)
    taps = [(cols[:, i * kw + j], i * dh * wp + j * dw) for i in range(kh) for j in range(kw)]
    cols_g = cols.reshape(g, -1, n * length)
    acc = np.empty(plan.wmat.shape[:2] + (n * length,), plan.dtype)
    transposed = None
    _product(plan, cols_g)  # times the two orientations for this shape once (exact either way)
    if plan.orientation[cols_g.shape] == "transposed":
        acc_t = np.empty((g, n * length, plan.wmat.shape[1]), plan.dtype)
        transposed = (cols_g.transpose(0, 2, 1), plan.wmat.transpose(0, 2, 1), acc_t, acc_t.transpose(0, 2, 1))
    acc3 = acc.reshape(co, n, length)
    requant = _bound_requant(rq, acc3.shape)
    y = np.empty((co, n, length), np.uint8)
    y_t = y.transpose(1, 0, 2)
    whole = length == ho * wo  # no columns past the right edge to drop
    x4, wmat = (n, c, h, w), plan.wmat
    matmul, xor = np.matmul, np.bitwise_xor

    def run(x: np.ndarray, out: np.ndarray) -> np.ndarray:
        if padded is not None:
            inner[...] = x.reshape(x4)
            src = padded.reshape(n, c, hp * wp).transpose(1, 0, 2)
        else:
            src = x.reshape(n, c, hp * wp).transpose(1, 0, 2)
        for dst, off in taps:
            dst[...] = src[:, :, off:off + length]
        if transposed is None:
            matmul(wmat, cols_g, acc)
        else:
            matmul(transposed[0], transposed[1], transposed[2])
            acc[...] = transposed[3]
        requant(acc3, y)
        if not biased_out:
            xor(y, 0x80, y)
        o = out.view(np.uint8).reshape(n, co, ho, wo)
        if whole:
            o.reshape(n, co, length)[...] = y_t
        else:
            o[...] = np.pad(y_t, ((0, 0), (0, 0), (0, ho * wp - length))).reshape(n, co, ho, wp)[:, :, :, :wo]
        return out

    return run


def depthwise_runner(plan: _Gemm, weight_shape, p, x_shape, biased_out: bool = False):
    """`run(x, out)`: conv_planned of a depthwise stride-1 conv (_depthwise_stride1, not a
    whole-plane window) in a fused requantization mode, bound once as conv_runner is; else
    None. The same exact integer sums (one einsum for a long 1-D kernel) and the same
    requantization operations, so the same values."""
    n = x_shape[0]
    _, c, h, w = p["x_shape4"]
    co, g = weight_shape[0], p["groups"]
    kh, kw = weight_shape[2:]
    (dh, dw), rq = p["dilations"], plan.requant
    top, left, bottom, right = p["pads"]
    hp, wp = h + top + bottom, w + left + right
    if (rq.mode not in _BINDABLE or tuple(p["strides"]) != (1, 1) or (kh, kw) == (hp, wp)
            or not (weight_shape[1] == 1 and g == co)):
        return None
    ho, wo = hp - dh * (kh - 1), wp - dw * (kw - 1)
    total = n * hp * wp
    length = total - (dh * (kh - 1) * wp + dw * (kw - 1))
    padded = np.full((n, c, hp, wp), p["x_zp"], np.int8) if any(p["pads"]) else None
    inner = None if padded is None else padded[:, :, top:top + h, left:left + w]
    src = np.empty((c, n, hp * wp), plan.dtype)
    src_t, src_flat = src.transpose(1, 0, 2), src.reshape(c, total)
    acc = np.zeros((c, total), plan.dtype)  # positions past `length` stay 0 (dropped)
    head, term = acc[:, :length], np.empty((c, length), plan.dtype)
    wm = plan.wmat.reshape(c, kh * kw)
    taps = [(src_flat[:, i * dh * wp + j * dw:i * dh * wp + j * dw + length], wm[:, i * kw + j:i * kw + j + 1])
            for i in range(kh) for j in range(kw)]
    # A long 1-D kernel (CSA's 9 to 49 taps) as one einsum over the taps' strided view: a
    # pass per tap costs more beyond ~8 taps. Exact in any summation order (see _gemm_dtype).
    windows = None
    if kh == 1 and kw >= 9:
        step = src_flat.strides[1]
        windows = np.lib.stride_tricks.as_strided(src_flat, (c, length, kw), (src_flat.strides[0], step, dw * step),
                                                  writeable=False)
        wk = np.ascontiguousarray(wm)
    acc3 = acc.reshape(c, n, hp * wp)
    requant = _bound_requant(rq, acc3.shape)
    y = np.empty((c, n, hp * wp), np.uint8)
    y4 = y.reshape(c, n, hp, wp)[:, :, :ho, :wo].transpose(1, 0, 2, 3)
    x3, x4 = (n, c, hp * wp), (n, c, h, w)
    multiply, add, xor = np.multiply, np.add, np.bitwise_xor

    def run(x: np.ndarray, out: np.ndarray) -> np.ndarray:
        if padded is not None:
            inner[...] = x.reshape(x4)
            src_t[...] = padded.reshape(x3)
        else:
            src_t[...] = x.reshape(x3)
        if windows is not None:
            np.einsum("clk,ck->cl", windows, wk, out=head)
        else:
            multiply(taps[0][0], taps[0][1], head)
            for tap, col in taps[1:]:
                multiply(tap, col, term)
                add(head, term, head)
        requant(acc3, y)
        if not biased_out:
            xor(y, 0x80, y)
        out.view(np.uint8).reshape(n, c, ho, wo)[...] = y4
        return out

    return run


def _whole_plane(xp: np.ndarray, plan: _Gemm, co: int, g: int) -> np.ndarray:
    """A conv whose window is the whole padded plane (one output position, any stride): its
    columns are the planes themselves, tap i*W + j being plane position (i, j), as in
    _im2col; one product per group instead of a copy per tap."""
    n, c, hp, wp = xp.shape
    cols = _scratch("cols", (c, hp * wp, n), plan.dtype)
    cols[...] = xp.reshape(n, c, hp * wp).transpose(1, 2, 0)
    acc = _product(plan, cols.reshape(g, -1, n))
    y = plan.requant(acc.reshape(co, n, 1), out=_scratch("y", (co, n, 1), np.int8))
    return np.array(y.transpose(1, 0, 2)).reshape(n, co, 1, 1)


def _depthwise_stride1(xp: np.ndarray, plan: _Gemm, kernel, dilations) -> np.ndarray:
    """Depthwise stride-1 conv as one multiply-add per tap over the whole batch.

    Channel-major: each channel's padded planes of all samples form one row of length
    N*Hp*Wp, and tap (i, j) is that row shifted by i*dh*Wp + j*dw. Positions whose window
    crosses a plane's edge are computed and dropped. float32 is exact as in _gemm_dtype.
    """
    n, c, hp, wp = xp.shape
    (kh, kw), (dh, dw) = kernel, dilations
    ho, wo = hp - dh * (kh - 1), wp - dw * (kw - 1)
    total = n * hp * wp
    length = total - (dh * (kh - 1) * wp + dw * (kw - 1))
    src = _scratch("cols", (c, n, hp * wp), plan.dtype)
    src[...] = xp.reshape(n, c, hp * wp).transpose(1, 0, 2)
    src = src.reshape(c, total)
    acc = _scratch("acc", (c, total), plan.dtype)
    acc[:, length:] = 0  # dropped positions: any defined value
    head, term = acc[:, :length], _scratch("term", (c, length), plan.dtype)
    w = plan.wmat.reshape(c, kh * kw)
    for i in range(kh):
        for j in range(kw):
            off, col = i * dh * wp + j * dw, w[:, i * kw + j:i * kw + j + 1]
            if i == j == 0:
                np.multiply(src[:, off:off + length], col, out=head)
            else:
                np.multiply(src[:, off:off + length], col, out=term)
                head += term
    y = plan.requant(acc.reshape(c, n, hp * wp), out=_scratch("y", (c, n, hp * wp), plan.requant.dtype))
    return np.array(y.reshape(c, n, hp, wp)[:, :, :ho, :wo].transpose(1, 0, 2, 3))


def fc(x, weight, bias, multiplier, shift, p, rounding):
    """x (..., K) -> (..., N): rows are all leading dimensions; x_zp folded into the bias."""
    return fc_planned(x, fc_plan(weight, bias, multiplier, shift, p, rounding))


def fc_plan(weight, bias, multiplier, shift, p, rounding, biased_input: bool = False) -> _Gemm:
    """The prepared constants of an fc step (for fc_planned), or with biased_input those of
    the same step on its input's biased form x + 128 (uint8 bits, see fc_runner): the same
    accumulators, since sum (x - zp) w = sum ((x + 128) - (zp + 128)) w."""
    if biased_input:
        p = {**p, "x_zp": p["x_zp"] + 128}
        return _gemm(weight, bias, multiplier, shift, p, rounding, None, (weight.shape[0],), x_max=255)
    return _gemm(weight, bias, multiplier, shift, p, rounding, None, (weight.shape[0],))


def fc_planned(x, plan: _Gemm):
    if plan.requant.mode in _BINDABLE and math.prod(x.shape[:-1]) * plan.wmat.shape[-1] <= _FC_SMALL:
        return _fc_small(x, plan)  # the same result with fewer numpy calls
    xf = _scratch("cols", x.shape, plan.dtype)
    np.copyto(xf, x)
    acc = _scratch("acc", x.shape[:-1] + plan.wmat.shape[-1:], plan.dtype)
    np.matmul(xf, plan.wmat, out=acc)
    return plan.requant(acc)


_FC_SMALL = 1 << 17  # output elements
_FUSED = ("fused", "fused_double")
_BINDABLE = _FUSED + ("int64",)  # the modes the bound runners take (int64 by its epilogue)


def _product_on(threads: int, a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a @ b on `threads` BLAS threads, then back to one."""
    if threads == 1:
        np.matmul(a, b, out=out)
        return
    blas.set_threads(threads)
    try:
        np.matmul(a, b, out=out)
    finally:
        blas.set_threads(1)


def fc_runner(plan: _Gemm, x_shape: tuple, budget: int, biased_in: bool = False, biased_out: bool = False):
    """`run(x, out)`: fc_planned of an int8 x of x_shape into the int8 array `out`, for a small
    output in the fused requantization mode (see _Requant), else None. Every constant and
    buffer is bound once: with tensors this small each numpy call's Python bookkeeping costs
    as much as its arithmetic, so a run makes the fewest calls (copy in, product, multiply,
    add, clip, truncating cast, sign flip) and looks nothing up. budget: the BLAS threads a
    product may use (see blas.allowed).

    Biased form: the uint8 bit pattern of y + 128, which the truncating cast produces, one
    sign flip (xor 0x80) before y's own bits. biased_out leaves the result in it (for
    consumers that read it: fc_plan(biased_input=True), LutPlan); biased_in reads x in it,
    with plan = fc_plan(..., biased_input=True). The float temporaries are per-thread scratch
    shared by all runners (the first call's buffers stay valid if scratch grows)."""
    rows = math.prod(x_shape[:-1])
    rq = plan.requant
    if rq.mode not in _BINDABLE or rows * plan.wmat.shape[-1] > _FC_SMALL:
        return None
    acc_shape = tuple(x_shape[:-1]) + plan.wmat.shape[-1:]
    i64 = rq.int64_epilogue(acc_shape) if rq.mode == "int64" else None
    f, c, ramp = (None, None, None) if i64 else rq._tiles(acc_shape)
    r = _scratch("fc_ramp", acc_shape, np.float64) if ramp is not None else None
    a, a_e = ramp if ramp is not None else (None, None)
    xf, acc = _scratch("fc_x", tuple(x_shape), plan.dtype), _scratch("fc_acc", acc_shape, plan.dtype)
    u = _scratch("fc_u", acc_shape, np.float64)
    xf.fill(0)  # _fc_threads times products on it
    threads = _fc_threads(plan, xf, acc, budget)
    w, lo, hi = plan.wmat, np.float64(rq.act_min + 128), np.float64(rq.act_max + 128)
    matmul, multiply, add, xor, clip = np.matmul, np.multiply, np.add, np.bitwise_xor, _clip
    views = _Views()

    def run(x: np.ndarray, out: np.ndarray) -> np.ndarray:
        xf[...] = views.bits(x) if biased_in else x  # assignment: np.copyto's dispatch costs ~0.6 us
        if threads == 1:
            matmul(xf, w, acc)
        else:
            _product_on(threads, xf, w, acc)
        y = views.bits(out)
        if i64 is not None:
            i64(acc, y)
        else:
            multiply(acc, f, u)  # the float32 acc is widened exactly first
            add(u, c, u)
            if r is not None:  # fused_double rounding: u + clip(u, a, a + e), see _Requant._fuse_double
                clip(u, a, a_e, r)
                add(u, r, u)
            clip(u, lo, hi, u)
            y[...] = u  # truncation = floor: u >= 0 after the clip (assignment casts unsafely)
        if not biased_out:
            xor(y, 0x80, y)
        return out

    return run


class _Views:
    """A runner's uint8 (and uint16) views of the arrays it is given, kept for the last array
    seen: a bound run passes the same buffers every time, and making a view costs ~0.8 us, as
    much as a small tensor's arithmetic."""

    __slots__ = ("arr8", "view8", "arr16", "view16")

    def __init__(self):
        self.arr8 = self.arr16 = None

    def bits(self, a: np.ndarray) -> np.ndarray:
        if a is not self.arr8:
            self.arr8, self.view8 = a, a.view(np.uint8)
        return self.view8

    def pairs(self, a: np.ndarray) -> np.ndarray:
        """The flat uint16 view of a C-contiguous array of even size."""
        if a is not self.arr16:
            self.arr16, self.view16 = a, a.reshape(-1).view(np.uint16)
        return self.view16


def _fc_small(x, plan: _Gemm):
    """fc_planned through this thread's fc_runner for x's shape (a few shapes kept)."""
    by_shape = getattr(plan.small, "by_shape", None)
    if by_shape is None:
        by_shape = plan.small.by_shape = {}
    budget = blas.allowed()
    run = by_shape.get((x.shape, budget))
    if run is None:
        if len(by_shape) >= 4:
            by_shape.clear()
        run = by_shape[(x.shape, budget)] = fc_runner(plan, x.shape, budget)
    return run(x, np.empty(x.shape[:-1] + plan.wmat.shape[-1:], np.int8))


def _fc_threads(plan: _Gemm, xf: np.ndarray, acc: np.ndarray, budget: int) -> int:
    """The BLAS thread count measured fastest for xf @ plan.wmat, of 1 and `budget`.

    A small dense product can run up to 2x faster on two BLAS threads where a conv's skinny
    one runs several times slower (see blas): the first call for a shape and thread budget
    times each count and remembers the winner. Every count gives the same exact values."""
    if budget == 1:
        return 1
    key = (xf.shape, budget)
    best = plan.blas_threads.get(key)
    if best is None:
        times = {}
        for k in (1, budget, 1, budget, 1, budget):
            start = time.perf_counter()
            _product_on(k, xf, plan.wmat, acc)
            times[k] = min(times.get(k, np.inf), time.perf_counter() - start)
        # more threads only for a clear gain: they cost a wake-up the timing may miss
        best = plan.blas_threads[key] = budget if times[budget] < 0.8 * times[1] else 1
    return best


# ---- elementwise ops on int8 operands as exact lookup tables -------------------------------
# add/sub/mul/requantize/concat have scalar parameters, so each output element is a function
# of its one or two int8 operands alone. The table of that function is the direct kernel
# below evaluated on every possible operand (pair), so looking it up is exact by
# construction; it replaces 3 requantizations per element by one gather. Tables are
# indexed by the operands' uint8 bit patterns (no +128 pass) and cached by parameter values.
_INT8_BY_BITS = np.arange(256, dtype=np.uint8).view(np.int8)  # int8 value of each bit pattern
_TABLES: dict = {}


def _table(key, build):
    """Cached table for `key`, built once by `build()`. Racing threads build equal tables."""
    table = _TABLES.get(key)
    if table is None:
        if len(_TABLES) > 512:  # bounded: tables are 64 KiB (pairs), at most 1 MiB (avgpool)
            _TABLES.clear()
        table = _TABLES[key] = build()
    return table


def _scalars(p, names):
    """The parameters `names` as a hashable key, or None unless each is a plain integer."""
    vals = tuple(p[k] for k in names)
    return vals if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in vals) else None


def _bits(x: np.ndarray) -> np.ndarray:
    return x.view(np.uint8)


_PAIR_MIN = 64  # elements: below it building the uint16 view costs more than it saves
# every uint16 value's two bytes, in memory order (so the pair tables hold for either byte order)
_PAIR_BYTES = np.arange(1 << 16, dtype=np.uint16).view(np.uint8).reshape(-1, 2)


def _pair_table(table: np.ndarray) -> np.ndarray:
    """The 65536-entry uint16 table of byte pairs for a 256-entry int8 table in bit order:
    looking up two int8 values at once (one uint16) is exact and, measured, 1.4-3x faster
    than one byte at a time: half the gathers, and numpy's take() reads uint16 indices
    directly with mode="wrap" (a uint8 index array is first converted to intp)."""
    return np.ascontiguousarray(table.view(np.int8)[_PAIR_BYTES]).view(np.uint16).reshape(-1)


def _take(table: np.ndarray, pairs: np.ndarray | None, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """table[bits(x)] for an int8 x (table: 256 int8 entries in bit order), into `out` (int8,
    x's shape) if given; by byte pairs when `pairs` is given and x and out allow it (even
    sizes, both C-contiguous)."""
    if out is None:
        out = np.empty(x.shape, np.int8)
    if (pairs is not None and x.size % 2 == 0 and x.size >= _PAIR_MIN and x.flags.c_contiguous
            and out.flags.c_contiguous):
        pairs.take(x.reshape(-1).view(np.uint16), None, out.reshape(-1).view(np.uint16), "wrap")
        return out
    idx = _scratch("idx", x.shape, np.intp)  # take() would convert any other index type
    idx[...] = _bits(x)
    return table.take(idx, None, out)  # the method: np.take's Python wrapper costs ~1 us


def _lookup1(table: np.ndarray, x: np.ndarray) -> np.ndarray:
    """table[bits(x)] for an int8 x; table has 256 entries in bit-pattern order."""
    pairs = None
    if x.size >= _PAIR_MIN and table.dtype == np.int8:
        pairs = _table(("pairs", table.tobytes()), lambda: _pair_table(table))
    return _take(table, pairs, x)


def _lookup2(table: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """table[bits(a), bits(b)] for int8 a, b broadcasting; table is (256, 256) in bit order."""
    shape = np.broadcast_shapes(a.shape, b.shape)
    # one operand a single value (a scalar const): one row or column of the table
    if b.size == 1 and a.shape == shape:
        return _lookup1(np.ascontiguousarray(table[:, _bits(b).item()]), a)
    if a.size == 1 and b.shape == shape:
        return _lookup1(table[_bits(a).item()], b)
    # the index bits(a) * 256 + bits(b) fits a uint16, which take() reads directly (mode
    # "wrap" never wraps: the table has 65536 entries); an intp index costs a wider pass
    idx = _scratch("idx16", shape, np.uint16)
    np.left_shift(_bits(a), 8, out=idx, dtype=np.uint16)
    np.bitwise_or(idx, _bits(b), out=idx)
    return table.reshape(-1).take(idx, None, np.empty(shape, table.dtype), "wrap")


def _is_int8(*xs) -> bool:
    return all(isinstance(x, np.ndarray) and x.dtype == np.int8 for x in xs)


_ADD_PARAMS = ("a_zp", "b_zp", "y_zp", "left_shift", "a_mult", "a_shift", "b_mult", "b_shift",
               "y_mult", "y_shift", "act_min", "act_max")
_MUL_PARAMS = ("a_zp", "b_zp", "y_zp", "left_shift", "y_mult", "y_shift", "act_min", "act_max")


def add_sub(a, b, p, rounding, subtract=False):
    key = _scalars(p, _ADD_PARAMS)
    if key is None or not _is_int8(a, b) or _wide(p):
        return _add_sub_direct(a, b, p, rounding, subtract)
    table = _table(("add_sub", rounding, subtract) + key, lambda: _add_sub_direct(
        _INT8_BY_BITS[:, None], _INT8_BY_BITS[None, :], p, rounding, subtract))
    return _lookup2(table, a, b)


def elementwise_table(op: str, p, rounding):
    """The (256, 256) int8 table of an add / sub / mul step (indexed by the operands' bits),
    or None when its parameters are not plain integers or it writes int16 (the lookups write
    int8: the direct kernel then runs)."""
    if _wide(p):
        return None
    if op in ("add", "sub"):
        key = _scalars(p, _ADD_PARAMS)
        return None if key is None else _table(("add_sub", rounding, op == "sub") + key, lambda: _add_sub_direct(
            _INT8_BY_BITS[:, None], _INT8_BY_BITS[None, :], p, rounding, op == "sub"))
    key = _scalars(p, _MUL_PARAMS)
    return None if key is None else _table(("mul", rounding) + key, lambda: _mul_direct(
        _INT8_BY_BITS[:, None], _INT8_BY_BITS[None, :], p, rounding))


def add_sub_plan(p, rounding, subtract=False):
    """`run(a, b)`: add_sub with these parameters, its table found once rather than per call."""
    table = elementwise_table("sub" if subtract else "add", p, rounding)
    if table is None:
        return lambda a, b: _add_sub_direct(a, b, p, rounding, subtract)
    return lambda a, b: _lookup2(table, a, b) if _is_int8(a, b) else _add_sub_direct(a, b, p, rounding, subtract)


def elementwise_runner(table: np.ndarray, a_shape: tuple, b_shape: tuple, biased_out: bool = False):
    """`run(a, b, out)`: table[bits(a), bits(b)] for int8 a of a_shape and b of b_shape
    (broadcasting) into the int8 array `out`, as _lookup2 computes it, with its index buffer
    made once; biased_out writes the bits of y + 128 (see fc_runner)."""
    flat = np.ascontiguousarray((table ^ np.int8(-128)) if biased_out else table).reshape(-1)
    idx = np.empty(np.broadcast_shapes(a_shape, b_shape), np.uint16)
    left_shift, bitwise_or, take = np.left_shift, np.bitwise_or, flat.take

    def run(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
        left_shift(a.view(np.uint8), 8, out=idx, dtype=np.uint16)
        bitwise_or(idx, b.view(np.uint8), out=idx)
        take(idx, None, out, "wrap")  # see _lookup2
        return out

    return run


def _add_sub_direct(a, b, p, rounding, subtract=False):
    ls = p["left_shift"]
    sa = _rq(a.astype(np.float64) - p["a_zp"], p["a_mult"], p["a_shift"], rounding, ls).astype(np.int64)
    sb = _rq(b.astype(np.float64) - p["b_zp"], p["b_mult"], p["b_shift"], rounding, ls).astype(np.int64)
    raw = sa - sb if subtract else sa + sb
    y = requant(raw, p["y_mult"], p["y_shift"], rounding)
    return _clamp8(y + p["y_zp"], p["act_min"], p["act_max"])


def mul(a, b, p, rounding):
    key = _scalars(p, _MUL_PARAMS)
    if key is None or not _is_int8(a, b) or _wide(p):
        return _mul_direct(a, b, p, rounding)
    table = _table(("mul", rounding) + key, lambda: _mul_direct(
        _INT8_BY_BITS[:, None], _INT8_BY_BITS[None, :], p, rounding))
    return _lookup2(table, a, b)


def mul_plan(p, rounding):
    """`run(a, b)`: mul with these parameters, its table found once rather than per call."""
    table = elementwise_table("mul", p, rounding)
    if table is None:
        return lambda a, b: _mul_direct(a, b, p, rounding)
    return lambda a, b: _lookup2(table, a, b) if _is_int8(a, b) else _mul_direct(a, b, p, rounding)


def _mul_direct(a, b, p, rounding):
    prod = (a.astype(np.float64) - p["a_zp"]) * (b.astype(np.float64) - p["b_zp"])
    y = _rq(prod, p["y_mult"], p["y_shift"], rounding, p["left_shift"])
    return _clamp8(y + p["y_zp"], p["act_min"], p["act_max"])


def requantize(x, zp_in, zp_out, mult, shift, rounding, left_shift=0):
    q = {"zp_in": zp_in, "zp_out": zp_out, "mult": mult, "shift": shift, "left_shift": left_shift}
    key = _scalars(q, tuple(q))
    if key is None or not _is_int8(x):
        return _requantize_direct(x, zp_in, zp_out, mult, shift, rounding, left_shift)
    table = _table(("requantize", rounding) + key, lambda: _requantize_direct(
        _INT8_BY_BITS, zp_in, zp_out, mult, shift, rounding, left_shift))
    return _lookup1(table, x)


def _requantize_direct(x, zp_in, zp_out, mult, shift, rounding, left_shift=0):
    y = _rq(x.astype(np.float64) - zp_in, mult, shift, rounding, left_shift)
    return _clamp8(y + zp_out)


def concat(xs, p, rounding, wide: bool = False):
    """wide: y is int16 (its inputs int8 or int16), each requantized input saturated to int16."""
    parts = []
    n = max(x.shape[0] for x in xs if x.ndim == xs[0].ndim)
    # a const input has batch 1: repeat it for every sample
    xs = [np.broadcast_to(x, (n,) + x.shape[1:]) if x.shape[0] == 1 else x for x in xs]
    for x, q in zip(xs, p["inputs"]):
        if q["identity"]:
            parts.append(x)
        elif wide:
            y = _rq(x.astype(np.float64) - q["zp"], q["mult"], q["shift"], rounding, p["left_shift"])
            parts.append(_clamp8(y + p["y_zp"], -32768, 32767))
        else:
            parts.append(requantize(x, q["zp"], p["y_zp"], q["mult"], q["shift"], rounding, p["left_shift"]))
    return np.concatenate(parts, axis=p["axis"]).astype(np.int16 if wide else np.int8, copy=False)


def lut(x, table):
    if not _is_int8(x):
        return table[x.astype(np.int16) + 128]
    return _lookup1(np.ascontiguousarray(table[_INT8_BY_BITS.astype(np.int16) + 128], dtype=np.int8), x)


class LutPlan:
    """A lut step's table (indexed by value + 128) reordered by bit pattern, so lookups need
    no +128 pass: entry u holds table[int8(u) + 128]; and its byte-pair table. variant()
    gives the tables for inputs and outputs in fc_runner's biased form."""

    __slots__ = ("table", "bits", "pairs", "variants")

    def __init__(self, table: np.ndarray):
        self.table = np.ascontiguousarray(table, dtype=np.int8)
        self.bits = np.ascontiguousarray(table[_INT8_BY_BITS.astype(np.int16) + 128], dtype=np.int8)
        self.pairs = _pair_table(self.bits)
        self.variants = {(False, False): (self.bits, self.pairs)}

    def variant(self, biased_in: bool, biased_out: bool) -> tuple[np.ndarray, np.ndarray]:
        """(256-entry table, pair table) indexed by x's bits, or by x + 128's (biased_in),
        holding y's bits, or y + 128's (biased_out)."""
        pair = self.variants.get((biased_in, biased_out))
        if pair is None:
            t = self.table if biased_in else self.bits  # the table is indexed by x + 128
            if biased_out:
                t = t ^ np.int8(-128)  # bits of y + 128: the sign bit flipped
            pair = self.variants[(biased_in, biased_out)] = (t, _pair_table(t))
        return pair


def lut_plan(table: np.ndarray) -> LutPlan:
    return LutPlan(table)


def lut_planned(x: np.ndarray, plan: LutPlan, out: np.ndarray | None = None) -> np.ndarray:
    """lut() of an int8 x with the table prepared by lut_plan, into `out` if given."""
    return _take(plan.bits, plan.pairs, x, out)


def lut_runner(plan: LutPlan, biased_in: bool = False, biased_out: bool = False):
    """`run(x, out)`: lut_planned into `out`, reading and writing fc_runner's biased forms
    as asked."""
    table, pairs = plan.variant(biased_in, biased_out)
    x_views, out_views = _Views(), _Views()
    take = pairs.take  # the method: np.take's Python wrapper costs ~1 us a call

    def run(x: np.ndarray, out: np.ndarray) -> np.ndarray:
        # the same two buffers as last time need no checks (a bound run's usual case)
        if not (x is x_views.arr16 and out is out_views.arr16):
            if not (x.size % 2 == 0 and x.size >= _PAIR_MIN and x.flags.c_contiguous and out.flags.c_contiguous):
                return _take(table, pairs, x, out)
            x_views.pairs(x)
            out_views.pairs(out)
        take(x_views.view16, None, out_views.view16, "wrap")  # see _take
        return out

    return run


def maxpool(x, p):
    """A global pool of many taps (the window is the whole plane, no padding) as one
    reduction over each contiguous plane, else maxpool_taps; the same maxima. (A reduction
    over a tiled view of small windows measured 10-20x slower than the taps' maxima.)"""
    (kh, kw), n, c, h, w = p["kernel"], *x.shape
    if (not any(p["pads"]) and (kh, kw) == (h, w) and kh * kw >= 32 and list(p["dilations"]) == [1, 1]
            and x.flags.c_contiguous):
        return x.reshape(n, c, 1, h * w).max(axis=3, keepdims=True)
    return maxpool_taps(x, p)


def maxpool_taps(x, p):
    """The maximum over kernel taps, tap by tap: the definition (any padding, stride, dilation)."""
    # padded taps hold -128, the int8 minimum, so they never win unless every tap is padding
    taps = _Taps(_pad4(x, p["pads"], -128), p["kernel"], p["strides"], p["dilations"])
    y = None
    for _, _, view in taps:
        y = view.copy() if y is None else np.maximum(y, view, out=y)
    return taps.finish(y)


def _avgpool_counts(x_hw, p, out_hw) -> np.ndarray:
    """(Ho, Wo) number of taps counted at each output position."""
    kh, kw = p["kernel"]
    if p["count_include_pad"] or not any(p["pads"]):
        return np.full(out_hw, kh * kw, dtype=np.int64)
    ones = _pad4(np.ones((1, 1) + tuple(x_hw)), p["pads"], 0.0)
    return sum(_tap(ones, i, j, out_hw, p["strides"], (1, 1)) for i in range(kh) for j in range(kw))[0, 0].astype(np.int64)


def avgpool(x, multiplier, shift, p, rounding):
    """The output is a function of the window sum S = sum (x - x_zp), an integer with
    |S| <= 256 * taps, and of the position's tap count: a table of that function, built by
    the direct kernel's own arithmetic (_rq) on every (count, S), gives exactly its values.
    The window sums are exact in int16/int32 (every partial sum is bounded like S)."""
    kh, kw = p["kernel"]
    span = 256 * kh * kw
    top, left, bottom, right = p["pads"]
    out_hw = ((x.shape[2] + top + bottom - kh) // p["strides"][0] + 1,
              (x.shape[3] + left + right - kw) // p["strides"][1] + 1)
    count = _avgpool_counts(x.shape[2:], p, out_hw)
    rows = np.unique(count)
    if rows.size * (2 * span + 1) > (1 << 20) or not _is_int8(x):
        return _avgpool_direct(x, multiplier, shift, p, rounding)
    key = ("avgpool", rounding, span, int(p["left_shift"]), int(p["y_zp"]), tuple(rows.tolist()),
           multiplier.tobytes(), shift.tobytes())

    def build():
        grid = np.arange(-span, span + 1, dtype=np.float64)[None, :]
        y = _rq(grid, multiplier[rows][:, None], shift[rows][:, None], rounding, p["left_shift"])
        return _clamp8(y + p["y_zp"]).reshape(-1)

    table = _table(key, build)
    sdt = np.int16 if span < (1 << 15) else np.int32
    n, c, h, w = x.shape
    (sh, sw), (ho, wo) = p["strides"], out_hw
    xs = _scratch("pad", (n, c, h + top + bottom, w + left + right), sdt)
    if any(p["pads"]):
        xs.fill(0)  # padded taps add nothing to S
    np.subtract(x, p["x_zp"], out=xs[:, :, top:top + h, left:left + w], dtype=sdt)
    if not any(p["pads"]) and out_hw == (1, 1):
        total = xs[:, :, :kh, :kw].sum(axis=(2, 3), keepdims=True, dtype=sdt)  # a global pool
    elif (sh, sw) == (1, 1):
        # taps as offsets into the whole flattened padded batch (one long row); positions
        # whose window crosses a plane's edge read other real values or padding, so their
        # junk sums stay within +-span (valid table indices), and are cropped at the end
        hp, wp = xs.shape[2:]
        flat = xs.reshape(-1)
        length = flat.size - ((kh - 1) * wp + (kw - 1))
        acc = _scratch("sum", (n * c, hp * wp), sdt)
        tail, head = acc.reshape(-1)[length:], acc.reshape(-1)[:length]
        tail[...] = 0
        for i in range(kh):
            for j in range(kw):
                tap = flat[i * wp + j:i * wp + j + length]
                np.copyto(head, tap) if i == j == 0 else np.add(head, tap, out=head)
        full_base = np.full((hp, wp), span, dtype=np.intp)  # junk positions: row 0, any S
        full_base[:ho, :wo] = np.searchsorted(rows, count) * (2 * span + 1) + span
        idx = _scratch("idx", acc.shape, np.intp)
        np.add(acc, full_base.reshape(-1), out=idx)
        return np.take(table, idx).reshape(n, c, hp, wp)[:, :, :ho, :wo]
    else:
        total = _scratch("sum", (n, c, ho, wo), sdt)
        for i in range(kh):
            for j in range(kw):
                tap = _tap(xs, i, j, out_hw, (sh, sw), (1, 1))
                np.copyto(total, tap) if i == j == 0 else np.add(total, tap, out=total)
    # index of (count, S): row of the position's count, then S + span
    base = (np.searchsorted(rows, count) * (2 * span + 1) + span).astype(np.intp)
    idx = _scratch("idx", total.shape, np.intp)
    np.add(total, base, out=idx)
    return np.take(table, idx)


def _avgpool_direct(x, multiplier, shift, p, rounding):
    kh, kw = p["kernel"]
    xs = _pad4(x.astype(np.float64) - p["x_zp"], p["pads"], 0.0)
    out_hw = _out_size(xs, (kh, kw), p["strides"], (1, 1))
    if not any(p["pads"]) and out_hw == (1, 1):
        total = xs[:, :, :kh, :kw].sum(axis=(2, 3), keepdims=True)  # a global pool
    else:
        taps = _Taps(xs, (kh, kw), p["strides"], (1, 1))
        total = None
        for _, _, view in taps:
            total = view.copy() if total is None else np.add(total, view, out=total)
        total = taps.finish(total)
    if p["count_include_pad"] or not any(p["pads"]):
        count = np.full(out_hw, kh * kw, dtype=np.int64)
    else:
        ones = _pad4(np.ones((1, 1) + x.shape[2:]), p["pads"], 0.0)
        count = sum(_tap(ones, i, j, out_hw, p["strides"], (1, 1)) for i in range(kh) for j in range(kw))[0, 0].astype(np.int64)
    y = _rq(np.ascontiguousarray(total), multiplier[count], shift[count], rounding, p["left_shift"])
    return _clamp8(y + p["y_zp"])


def softmax(x, exp_table, p, rounding):
    """program.py's softmax, one line a formula: TFLite's int8 softmax, then the output
    requantization (the identity for TFLite's output scale 1/256)."""
    axis = p["axis"]
    d = x.max(axis=axis, keepdims=True).astype(np.int64) - x.astype(np.int64)
    e = exp_table[d].astype(np.int64)  # exp(x - max) in Q0.31
    total = rounding_divide_by_pot(e, 12).sum(axis=axis, keepdims=True)  # in Q12.19
    r, n = tflite_softmax.reciprocal(total)  # 1 / total = r * 2^-31 * 2^-n
    prob = rounding_divide_by_pot(srdhm(r, e), n + 31 - p["prob_bits"])  # in Q(prob_bits)
    y = requant(prob << p["left_shift"], p["y_mult"], p["y_shift"], rounding)
    return _clamp8(y + p["y_zp"])


def layernorm(x, gamma, beta, p, rounding):
    """The layernorm step of program.py, row by row over the last axis."""
    c = x.shape[-1]
    e = x.reshape(-1, c).astype(np.int64) - p["x_zp"]
    s = e.sum(axis=1)
    d2 = np.maximum(c * (e * e).sum(axis=1) - s * s + p["eps"], 1)
    k = np.empty(d2.shape, np.int64)
    inv = np.empty(d2.shape, np.int64)
    for i, dv in enumerate(d2.tolist()):  # exact integer square roots (Python ints)
        k[i] = (62 - dv.bit_length()) // 2
        inv[i] = (1 << 61) // math.isqrt(dv << (2 * int(k[i])))
    sh = (61 - k - p["frac_bits"])[:, None]
    n = ((c * e - s[:, None]) * inv[:, None] + (np.int64(1) << (sh - 1))) >> sh
    acc = n * gamma.astype(np.int64) + beta.astype(np.int64)
    y = requant(acc, p["y_mult"], p["y_shift"], rounding)
    return _clamp8(y + p["y_zp"]).reshape(x.shape)


def pad(x, p):
    rank = x.ndim
    pads = p["pads"]
    width = [(pads[i], pads[i + rank]) for i in range(rank)]
    return np.pad(x, width, constant_values=p["value"]).astype(np.int8)


def slice_(x, p):
    idx = tuple(slice(s, e, st) for s, e, st in zip(p["starts"], p["ends"], p["steps"]))
    return np.ascontiguousarray(x[idx])
