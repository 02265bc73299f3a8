"""Streaming activation statistics for calibration, with memory independent of the set size.

The float model runs in onnxruntime with the tensors to calibrate exposed as outputs, one
batch at a time; each batch updates per-tensor statistics and is dropped. MinMax needs one
pass. Histogram methods (percentile, entropy, mse) take a second pass over fixed-range
histograms (2048 bins spanning the first pass's min..max; 16384 for percentile, whose
thresholds sit in the sparse tails), so nothing grows with the set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import onnx

from edgevio.errors import UserError
from edgevio.onnxutil import graph_inputs, node_label

RANGE_METHODS = ("minmax", "percentile", "entropy", "mse")
METHODS = RANGE_METHODS + ("auto",)  # auto: per tensor, the range method chosen on held-back samples
BINS = 2048
# Percentile thresholds are bin edges deep in the tails: 2048 bins over a signed range rounded
# them out by up to 1/1024 of a side. onnxruntime's |x| histogram has at least 2048 bins per
# side (its width is set by the first batch, then extended); 8192 per side is finer than that.
# 128 KiB per tensor, independent of the set size.
PERCENTILE_BINS = 16384


@dataclass
class TensorStats:
    lo: float = np.inf
    hi: float = -np.inf
    hist: np.ndarray | None = None
    edges: tuple[float, float] | None = None
    # SQNR accumulators are filled elsewhere; kept here for one record per tensor
    extra: dict = field(default_factory=dict)
    # "inf" or "NaN" once the tensor held a non-finite value (the float model overflowed);
    # min/max then cover its finite values only, and quantize refuses the tensor
    nonfinite: str | None = None

    def update_minmax(self, a: np.ndarray) -> None:
        if a.size:
            lo, hi = float(a.min()), float(a.max())
            if not (math.isfinite(lo) and math.isfinite(hi)):  # min/max are NaN or inf if any value is
                finite = np.isfinite(a)
                if self.nonfinite != "NaN":
                    self.nonfinite = "NaN" if np.isnan(a).any() else "inf"
                a = a[finite]
                if not a.size:
                    return
                lo, hi = float(a.min()), float(a.max())
            self.lo = min(self.lo, lo)
            self.hi = max(self.hi, hi)

    def start_histogram(self, bins: int = BINS) -> None:
        lo, hi = min(self.lo, 0.0), max(self.hi, 0.0)
        if hi - lo < 1e-12:
            hi = lo + 1e-12
        self.edges = (lo, hi)
        self.hist = np.zeros(bins, dtype=np.int64)

    def update_histogram(self, a: np.ndarray) -> None:
        lo, hi = self.edges
        n = len(self.hist)
        idx = ((a.ravel().astype(np.float64) - lo) * (n / (hi - lo))).astype(np.int64)
        np.clip(idx, 0, n - 1, out=idx)
        self.hist += np.bincount(idx, minlength=n)


def batchable_model(model: onnx.ModelProto) -> onnx.ModelProto | None:
    """The model with a symbolic batch dimension, or None when its graph hard-codes batch 1."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    del m.graph.value_info[:]
    for vi in list(m.graph.input) + list(m.graph.output):
        dims = vi.type.tensor_type.shape.dim
        if len(dims) and dims[0].dim_value == 1:
            dims[0].ClearField("dim_value")
            dims[0].dim_param = "batch"
    return m


def input_shape(vi: onnx.ValueInfoProto) -> tuple[int, ...]:
    return tuple(d.dim_value for d in vi.type.tensor_type.shape.dim)


def sample_shape(vi: onnx.ValueInfoProto) -> tuple[int, ...]:
    """One sample of a model input in a samples-first .npz: the input without its leading
    batch of 1, or the whole input when its first dimension is something else."""
    shape = input_shape(vi)
    return shape[1:] if shape[:1] == (1,) else shape


def _session(model: onnx.ModelProto, quiet: bool = False):
    import onnxruntime as ort

    so = ort.SessionOptions()
    # Basic only: higher levels fuse QDQ into x86 int8 kernels that can saturate (u8s8).
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    so.log_severity_level = 4 if quiet else 3  # quiet: a probe whose failure is expected
    so.intra_op_num_threads = 2
    # threads that sleep between ops rather than spin: a spin-wait burns a core that the
    # search's other trials (or other users) need, for no change in any value
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's Fail / InvalidGraph / NotImplemented: one sentence
        raise OrtError(f"onnxruntime cannot load the model: {_ort_message(exc)}", _ort_message(exc)) from None


class OrtError(UserError):
    """onnxruntime refused or failed on a model; `detail` is its own message, on one line."""

    def __init__(self, sentence: str, detail: str):
        super().__init__(sentence)
        self.detail = detail


def _ort_message(exc: Exception) -> str:
    """onnxruntime's error on one bounded line, without its '[ONNXRuntimeError] : 1 : FAIL :' prefix
    (the node it names stays in)."""
    import re

    text = " ".join(str(exc).split()) or exc.__class__.__name__
    text = re.sub(r"^\[ONNXRuntimeError\] : \d+ : \w+ : ", "", text)
    return text[:300] + ("..." if len(text) > 300 else "")


class BatchRunner:
    """Runs a model on samples-first arrays, in batches when the graph allows it."""

    def __init__(self, model: onnx.ModelProto, outputs: list[str], batch: int = 64):
        m = onnx.ModelProto()
        m.CopyFrom(model)
        have = {o.name for o in m.graph.output}
        for name in outputs:
            if name not in have:
                m.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
        self.outputs = outputs
        self.input_names = [vi.name for vi in graph_inputs(m)]
        # inputs whose first dimension is not a batch of 1 (a recurrent state (layers, 1, H)):
        # each sample is the whole tensor, fed one at a time
        self.whole = {vi.name for vi in graph_inputs(m) if sample_shape(vi) == input_shape(vi)}
        self.batch = 1
        self.sess = _session(m)
        dyn = batchable_model(m)
        if batch > 1 and dyn is not None and not self.whole:
            try:
                sess = _session(dyn, quiet=True)
                probe = {vi.name: np.zeros([2] + [d.dim_value for d in vi.type.tensor_type.shape.dim[1:]], np.float32)
                         for vi in graph_inputs(m)}
                got = sess.run(outputs, probe)
                if all(g.shape[:1] == (2,) for g in got):
                    self.sess, self.batch = sess, batch
            except Exception:
                pass  # the graph hard-codes batch 1 (a Reshape to (1, ...)): run sample by sample

    def run(self, data: dict[str, np.ndarray]) -> Iterator[dict[str, np.ndarray]]:
        """Per batch: the inputs fed and the requested outputs, by name."""
        n = len(next(iter(data.values())))
        for start in range(0, n, self.batch):
            feed = {k: np.ascontiguousarray(data[k][start] if k in self.whole else data[k][start:start + self.batch],
                                            dtype=np.float32) for k in self.input_names}
            try:
                got = self.sess.run(self.outputs, feed)
            except Exception as exc:  # a node that fails at run time (shapes, a kernel's limits)
                raise OrtError(f"onnxruntime failed running the model: {_ort_message(exc)}", _ort_message(exc)) from None
            yield {**feed, **dict(zip(self.outputs, got))}


def check_calibration(model: onnx.ModelProto, calib: dict[str, np.ndarray], path: str, what: str = "calibration") -> int:
    """Arrays must match the model's inputs by name and per-sample shape; returns N. `what`
    names the file's role in the sentences ("calibration", "inputs")."""
    counts = set()
    for vi in graph_inputs(model):
        if vi.name not in calib:
            raise UserError(f"{what} file {path} has no array for model input {vi.name!r} (it has: {', '.join(sorted(calib)) or 'nothing'}).")
        want = sample_shape(vi)
        arr = calib[vi.name]
        if arr.ndim == 0 or tuple(arr.shape[1:]) != want:
            raise UserError(f"{what} array {vi.name!r} in {path} has per-sample shape {tuple(arr.shape[1:])}, but the model input expects {want} (samples first).")
        if arr.dtype.kind not in "fiu":
            raise UserError(f"{what} array {vi.name!r} in {path} has dtype {arr.dtype}; expected numbers.")
        for start in range(0, arr.shape[0], 1024):  # in chunks: arr may be read lazily from disk
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr[start:start + 1024])):
                raise UserError(f"{what} array {vi.name!r} in {path} contains NaN or infinite values.")
        counts.add(arr.shape[0])
    if len(counts) != 1 or 0 in counts:
        raise UserError(f"{what} arrays in {path} disagree on the number of samples or are empty: {sorted(counts)}.")
    return counts.pop()


def check_finite(model: onnx.ModelProto, stats: dict[str, TensorStats], path: str) -> None:
    """Refuse a calibration on which the float model overflows: name the first tensor (in
    graph order, so the origin of the overflow rather than what it spread to) that went
    non-finite, and the node producing it."""
    producer = {o: n for n in model.graph.node for o in n.output if o}
    order = [vi.name for vi in graph_inputs(model)] + [o for n in model.graph.node for o in n.output if o]
    for t in order + [t for t in stats if t not in producer]:
        s = stats.get(t)
        if s is None or s.nonfinite is None:
            continue
        node = producer.get(t)
        where = f"tensor {t!r} (output of {node_label(node)})" if node is not None else f"model input {t!r}"
        raise UserError(f"calibration drives {where} to a non-finite range ({s.nonfinite}): the float model "
                        f"overflows on {path}; check the calibration data's scale.")


def collect(model: onnx.ModelProto, tensors: list[str], calib: dict[str, np.ndarray], method: str,
            batch: int = 64, path: str = "the calibration data") -> dict[str, TensorStats]:
    """Per-tensor statistics for `tensors` (graph inputs included) over the calibration set.
    Raises UserError when the float model produces inf or NaN on it (`path` names the set)."""
    float_inputs = {vi.name for vi in graph_inputs(model)}
    runner = BatchRunner(model, [t for t in tensors if t not in float_inputs], batch)
    stats = {t: TensorStats() for t in tensors}

    # one pass over the data for min/max, a second for histograms; inputs and inner
    # tensors alike come from the same batches, read once per pass
    for out in runner.run(calib):
        for t in tensors:
            stats[t].update_minmax(out[t])
    check_finite(model, stats, path)  # before the histograms: their edges need finite ranges
    if method != "minmax":
        bins = PERCENTILE_BINS if method in ("percentile", "auto") else BINS
        for s in stats.values():
            s.start_histogram(bins)
        for out in runner.run(calib):
            for t in tensors:
                stats[t].update_histogram(out[t])
    return stats


# ---- range selection ---------------------------------------------------------------------

def _centers(s: TensorStats) -> np.ndarray:
    lo, hi = s.edges
    n = len(s.hist)
    return lo + (np.arange(n) + 0.5) * ((hi - lo) / n)


def range_for(s: TensorStats, method: str, percentile: float) -> tuple[float, float]:
    """The real interval [lo, hi] that int8 levels -128..127 will span."""
    if not np.isfinite(s.lo):
        return 0.0, 1.0
    if method == "minmax" or s.hist is None or s.hist.sum() == 0:
        return s.lo, s.hi
    if method == "percentile":
        return _percentile_range(s, percentile)
    if method in ("mse", "entropy"):
        s = _coarse(s)
        return _mse_range(s) if method == "mse" else _entropy_range(s)
    raise UserError(f"calibration method {method!r} is not one of {', '.join(METHODS)}.")


def _coarse(s: TensorStats) -> TensorStats:
    """A percentile-resolution histogram summed down to BINS bins over the same edges: exactly
    the histogram mse and entropy are defined on (and 8x less work for --method auto)."""
    if s.hist is None or len(s.hist) <= BINS or len(s.hist) % BINS:
        return s
    return TensorStats(lo=s.lo, hi=s.hi, hist=s.hist.reshape(BINS, -1).sum(axis=1), edges=s.edges)


def _percentile_range(s: TensorStats, p: float) -> tuple[float, float]:
    """Keep p% of the values: clip (100 - p)% of them in all, as onnxruntime does (this used to
    clip (100 - p)% on each tail, twice as much on signed tensors).

    A tensor with both signs loses half of that on each tail (onnxruntime's asymmetric rule;
    its default folds both tails into one |x| threshold);
    a one-signed tensor (after Relu) loses it all on its one tail, as under either rule.
    Each threshold is the bin edge just outside the quantile, so at most that much is clipped.
    """
    cdf = np.cumsum(s.hist) / s.hist.sum()
    lo_e, hi_e = s.edges
    width = (hi_e - lo_e) / len(s.hist)
    tail = (100.0 - p) / 100.0
    if s.lo < 0 < s.hi:
        tail /= 2
    lo_bin = int(np.searchsorted(cdf, tail, side="left"))
    hi_bin = int(np.searchsorted(cdf, 1.0 - tail, side="left"))
    lo = lo_e + lo_bin * width if s.lo < 0 else s.lo
    hi = lo_e + (hi_bin + 1) * width if s.hi > 0 else s.hi
    return max(lo, s.lo), min(hi, s.hi)


def _quant_error(centers, counts, lo, hi) -> np.ndarray:
    """Expected squared error of int8-quantizing the histogram with each candidate [lo, hi]."""
    lo = np.minimum(lo, 0.0)[:, None]
    hi = np.maximum(hi, 0.0)[:, None]
    scale = np.maximum((hi - lo) / 255.0, 1e-30)
    zp = np.clip(np.rint(-128 - lo / scale), -128, 127)
    q = np.clip(np.rint(centers[None, :] / scale) + zp, -128, 127)
    err = (q - zp) * scale - centers[None, :]
    return (err * err * counts[None, :]).sum(axis=1)


def heldback_error(s: TensorStats, lo: float, hi: float) -> float:
    """Expected squared error of int8 over [lo, hi] on the values histogrammed in `s`."""
    if s.hist is None or s.hist.sum() == 0:
        return 0.0
    return float(_quant_error(_centers(s), s.hist.astype(np.float64), np.array([lo]), np.array([hi]))[0])


def choose_methods(fit: dict[str, TensorStats], val: dict[str, TensorStats], percentile: float) -> dict[str, str]:
    """Per tensor, the range method whose range (from the fit samples) quantizes the
    held-back samples with the least squared error (ties: the earlier in RANGE_METHODS)."""
    out = {}
    for t, s in fit.items():
        errs = [(heldback_error(val[t], *range_for(s, m, percentile)), i, m) for i, m in enumerate(RANGE_METHODS)]
        out[t] = min(errs)[2]
    return out


def _mse_range(s: TensorStats) -> tuple[float, float]:
    centers, counts = _centers(s), s.hist.astype(np.float64)
    fracs = np.linspace(0.05, 1.0, 96)
    lo_c = np.asarray(s.lo * fracs if s.lo < 0 else np.full_like(fracs, s.lo))
    hi_c = np.asarray(s.hi * fracs if s.hi > 0 else np.full_like(fracs, s.hi))
    # search a shared fraction first, then refine each side with the other fixed
    best = int(np.argmin(_quant_error(centers, counts, lo_c, hi_c)))
    lo, hi = lo_c[best], hi_c[best]
    if s.lo < 0 and s.hi > 0:
        hi = hi_c[int(np.argmin(_quant_error(centers, counts, np.full_like(hi_c, lo), hi_c)))]
        lo = lo_c[int(np.argmin(_quant_error(centers, counts, lo_c, np.full_like(lo_c, hi))))]
    return float(lo), float(hi)


def _entropy_range(s: TensorStats) -> tuple[float, float]:
    """KL-divergence threshold (TensorRT style) on |x|, applied to the side(s) present."""
    centers, counts = _centers(s), s.hist.astype(np.float64)
    amax = max(abs(s.lo), abs(s.hi))
    nb = 512
    mag = np.histogram(np.abs(centers), bins=nb, range=(0.0, amax), weights=counts)[0]
    levels = 128 if s.lo < 0 < s.hi else 256
    best_t, best_kl = nb, np.inf
    for t in range(levels, nb + 1, 4):
        p = mag[:t].copy()
        p[t - 1] += mag[t:].sum()  # the reference keeps the clipped mass in its last bin
        if p.sum() == 0:
            continue
        # the candidate quantizes the unclipped bins only, then expands over non-empty bins
        sliced = mag[:t]
        q = np.zeros(t)
        for c in np.array_split(np.arange(t), levels):
            nz = sliced[c] > 0
            if nz.any():
                q[c[nz]] = sliced[c].sum() / nz.sum()
        pn, qn = p / p.sum(), q / max(q.sum(), 1e-30)
        mask = pn > 0
        kl = float(np.sum(pn[mask] * np.log(pn[mask] / np.maximum(qn[mask], 1e-30))))
        if kl < best_kl:
            best_kl, best_t = kl, t
    thr = best_t * amax / nb
    return max(s.lo, -thr), min(s.hi, thr)
