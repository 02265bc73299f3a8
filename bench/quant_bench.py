"""Quantizer and reference-interpreter benchmarks (issue 2), each figure beside its peer
measured in the same run on the same work:

- quantize wall time vs onnxruntime.quantization.quantize_static (same model, calibration
  set and method);
- peak RSS of `edgevio quantize` with 10k vs 1k calibration samples (fresh processes);
- output SQNR of the int8 model vs float on held-out data, edgevio vs quantize_static;
- reference interpreter throughput vs onnxruntime on the QDQ model, batch 256 (each engine's
  best of >= 7 runs and ~0.2 s; onnxruntime with its default threads, and with one);
- issue 13: held-out output SQNR of edgevio's methods (plain MinMax, the default;
  --bias-correction auto, which uses bias correction when it raises SQNR on held-back
  calibration samples; that with --output-bits 8 instead of the default int16 graph outputs;
  that with AdaRound) against quantize_static MinMax and Entropy on the same calibration set,
  with each one's quantize time. `--models a,b` limits the models.
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from edgevio import fileio, testmodels

MODELS = ("seed000_csa_mcu", "conv1d", "depthwise_pools", "mlp")
METHOD_MODELS = MODELS + ("seed003_mcu",)
ADAROUND_ITERS = 200
# edgevio's variants in the issue-13 rows: label -> quantize() options
VARIANTS = {
    "minmax": {"equalization": "off", "bias_correction": "off", "output_bits": 8},  # the peer's work (run_methods takes it from _versus_ort)
    "default": {"bias_correction": "auto"},
    "default_out8": {"bias_correction": "auto", "output_bits": 8},
    "default+adaround": {"bias_correction": "auto", "adaround_iters": ADAROUND_ITERS},
}


def _export(name: str, path: Path) -> tuple[str, tuple[int, ...]]:
    """Float ONNX of a zoo or test model; returns its input name and per-sample shape."""
    import onnx

    if name in testmodels.NAMES:
        testmodels.export(name, path)
    else:
        from edgevio.export import export

        export(name, path)
    m = onnx.load(str(path))
    vi = m.graph.input[0]
    return vi.name, tuple(d.dim_value for d in vi.type.tensor_type.shape.dim[1:])


def _data(input_name, shape, n, seed):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n,) + shape).astype(np.float32)
    return {input_name: x}


class _Reader:
    def __init__(self, data, name):
        self.rows = iter([{name: data[name][i:i + 1]} for i in range(len(data[name]))])

    def get_next(self):
        return next(self.rows, None)


def _ort_quantize(fpath, data, name, out, method):
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    meth = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
            "entropy": CalibrationMethod.Entropy}[method]
    with contextlib.redirect_stdout(io.StringIO()):  # its entropy calibrator prints progress
        quantize_static(str(fpath), str(out), _Reader(data, name), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, calibrate_method=meth,
                        extra_options={"CalibPercentile": 99.99})


def sqnr_db(ref: np.ndarray, est: np.ndarray) -> float:
    """10 log10(signal / noise) of `est` against `ref`, in float64 (noise floored at 1e-30)."""
    ref, est = ref.astype(np.float64), est.astype(np.float64)
    return float(10 * np.log10((ref ** 2).sum() / max(((ref - est) ** 2).sum(), 1e-30)))


def _sqnr(float_path, q_path, data) -> float:
    return _sqnrs(float_path, q_path, data)[0]


def _sqnrs(float_path, q_path, data) -> tuple[float, float]:
    """Held-out output SQNR (dB) of the int8 model against float, and that of the output's
    input-dependent part: signal the float output less its mean over the samples (per
    element), noise the same. Where the output is nearly a constant the first scores only
    how well int8 reproduces that constant; the second, what the input does to it."""
    from edgevio.infer import run_onnxruntime

    f = run_onnxruntime(float_path, data)
    q = run_onnxruntime(q_path, data)
    k = next(iter(f))
    return round(sqnr_db(f[k], q[k]), 2), round(sqnr_db(f[k] - f[k].mean(axis=0), q[k] - f[k].mean(axis=0)), 2)


# The child's own peak: VmHWM of its address space. (ru_maxrss is not: Linux carries the
# forking parent's resident size over exec, so a child of this torch-laden process reported
# ~570 MiB for a quantize that peaks at ~160.)
_RSS_SCRIPT = """
import resource, sys
from edgevio.quant.quantize import quantize
quantize(sys.argv[1], sys.argv[2], sys.argv[3])
try:
    hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
    print(int(hwm.split()[1]))
except OSError:
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _peak_rss_kib(fpath, calib, out) -> int:
    res = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, str(fpath), str(calib), str(out)],
                         capture_output=True, text=True, check=True, timeout=1200)
    return int(res.stdout.strip().splitlines()[-1])


def _sizes(quick: bool) -> tuple[int, int]:
    """Calibration and held-out samples of both tables (the same, so they share MinMax)."""
    return (300, 100) if quick else (1000, 500)


def _versus_ort(fpath, cpath, calib, inp, held, tmp, method) -> dict:
    """edgevio's plain `method` (no equalization, no bias correction, int8 outputs: the same
    work as the peer) and quantize_static's, from the same calibration set: seconds and
    held-out SQNR."""
    from edgevio.quant.quantize import quantize

    ours, peer = tmp / f"{fpath.stem}.{method}.q.onnx", tmp / f"{fpath.stem}.{method}.ort.q.onnx"
    t0 = time.perf_counter()
    quantize(fpath, cpath, ours, method=method, sqnr=False, equalization="off", bias_correction="off", output_bits=8)
    t1 = time.perf_counter()
    _ort_quantize(fpath, calib, inp, peer, method)
    t2 = time.perf_counter()
    (sq, centered), (ort_sq, ort_centered) = _sqnrs(fpath, ours, held), _sqnrs(fpath, peer, held)
    return {"seconds": t1 - t0, "ort_seconds": t2 - t1, "sqnr_db": sq, "ort_sqnr_db": ort_sq,
            "centered_sqnr_db": centered, "ort_centered_sqnr_db": ort_centered}


def _model_data(name: str, tmp: Path, n_cal: int, n_held: int):
    """A model's float ONNX in tmp, its input name, the calibration set (in memory and as
    .npz) and the held-out set: the same seeds for every table."""
    fpath = tmp / f"{name}.onnx"
    inp, shape = _export(name, fpath)
    calib = _data(inp, shape, n_cal, 0)
    cpath = tmp / f"{name}.calib.npz"
    fileio.write_npz(cpath, calib)
    return fpath, inp, calib, cpath, _data(inp, shape, n_held, 1)


def run(quick: bool = False) -> list[dict]:
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize
    from edgevio.refint.interpreter import Session, quantize_inputs

    rows = []
    n_cal, n_held = _sizes(quick)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in MODELS:
            fpath, inp, calib, cpath, held = _model_data(name, tmp, n_cal, n_held)
            row = {"model": name, "calibration_samples": n_cal, "heldout_samples": n_held}
            for method in ("minmax", "percentile"):
                r = _versus_ort(fpath, cpath, calib, inp, held, tmp, method)
                if method == "minmax":
                    row["minmax_versus_ort"] = r  # the issue-13 table's MinMax cells
                row[f"quantize_s_{method}"] = round(r["seconds"], 3)
                row[f"ort_quantize_s_{method}"] = round(r["ort_seconds"], 3)
                row[f"sqnr_db_{method}"] = r["sqnr_db"]
                row[f"ort_sqnr_db_{method}"] = r["ort_sqnr_db"]
            t0 = time.perf_counter()
            quantize(fpath, cpath, tmp / f"{name}.q.onnx", method="mse", equalization="off",
                     bias_correction="off", output_bits=8)  # mse, with the SQNR report; int8 as the rows above
            row["quantize_s_default"] = round(time.perf_counter() - t0, 3)
            row["sqnr_db_default"] = round(_sqnr(fpath, tmp / f"{name}.q.onnx", held), 2)
            # interpreter vs onnxruntime on the same QDQ model, batch 256; each engine's
            # session made once and run once before timing
            prog = lower_qdq(tmp / f"{name}.q.onnx")
            batch = _data(inp, calib[inp].shape[1:], 256, 2)
            xq = quantize_inputs(prog, batch)
            session = Session(prog)
            session.run(xq)
            ort_default = _ort_batch_session(tmp / f"{name}.q.onnx")
            ort_one = _ort_batch_session(tmp / f"{name}.q.onnx", threads=1)
            # Each engine in its own block: onnxruntime's worker threads keep spinning for a
            # while after a run and would steal the second core from an interleaved rival.
            row["refint_ms_b256"] = round(_best_ms(lambda: session.run(xq)), 3)
            row["ort_ms_b256"] = round(_best_ms(lambda: ort_default.run(None, batch)), 3)
            row["ort1_ms_b256"] = round(_best_ms(lambda: ort_one.run(None, batch)), 3)
            rows.append(row)
        # memory: 1k vs 10k calibration samples of the seed-000 model, fresh processes
        name = MODELS[0]
        fpath = tmp / f"{name}.onnx"
        inp, shape = _export(name, fpath)
        mem = {"model": name}
        for n in ((300, 3000) if quick else (1000, 10000)):
            cpath = tmp / f"mem{n}.npz"
            fileio.write_npz(cpath, _data(inp, shape, n, 3))
            mem[f"peak_rss_mib_{n}"] = round(_peak_rss_kib(fpath, cpath, tmp / "mem.q.onnx") / 1024, 1)
        rows.append(mem)
    return rows


def output_caps(float_path, calib, held) -> dict[str, float]:
    """Held-out SQNR (dB) of the float model with only its output tensor quantized, from the
    calibration set's min/max: int8 (asymmetric) and int16 (symmetric), the ceiling each output
    width puts on the whole model's SQNR."""
    from edgevio.infer import run_onnxruntime
    from edgevio.quant.qdq import qparams16_from_range, qparams_from_range

    cal, ref = run_onnxruntime(float_path, calib), run_onnxruntime(float_path, held)
    k = next(iter(ref))
    lo, hi = float(cal[k].min()), float(cal[k].max())
    r = ref[k].astype(np.float64)
    out = {}
    for bits, qp, (qmin, qmax) in ((8, qparams_from_range(lo, hi), (-128, 127)),
                                   (16, qparams16_from_range(lo, hi), (-32768, 32767))):
        q = np.clip(np.rint(r / qp.scale) + qp.zero_point, qmin, qmax)
        d = (q - qp.zero_point) * qp.scale - r
        out[f"cap_db_int{bits}"] = round(sqnr_db(r, d + r), 2)
    return out


def run_methods(quick: bool = False, models=METHOD_MODELS, minmax: dict[str, dict] | None = None) -> list[dict]:
    """Issue 13: per model, held-out output SQNR and quantize seconds of edgevio's variants
    and of quantize_static MinMax / Entropy, all from the same calibration set. `minmax`:
    model -> run()'s `minmax_versus_ort` (same sizes, seeds and work), not measured again."""
    from edgevio.infer import run_onnxruntime
    from edgevio.quant.quantize import quantize

    n_cal, n_held = _sizes(quick)
    minmax = minmax or {}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in models:
            fpath, inp, calib, cpath, held = _model_data(name, tmp, n_cal, n_held)
            row = {"model": name, "calibration_samples": n_cal, "heldout_samples": n_held,
                   **output_caps(fpath, calib, held)}
            ref = run_onnxruntime(fpath, held)
            y = next(iter(ref.values())).astype(np.float64)
            # how much of the output the input moves: near 0, SQNR scores only a constant's offset
            row["output_spread"] = float(y.std(axis=0).mean() / max(np.sqrt((y ** 2).mean()), 1e-30))
            mm = minmax.get(name) or _versus_ort(fpath, cpath, calib, inp, held, tmp, "minmax")
            row.update(seconds_minmax=round(mm["seconds"], 2), sqnr_db_minmax=mm["sqnr_db"],
                       ort_seconds_minmax=round(mm["ort_seconds"], 2), ort_sqnr_db_minmax=mm["ort_sqnr_db"],
                       centered_sqnr_db_minmax=mm["centered_sqnr_db"],
                       ort_centered_sqnr_db_minmax=mm["ort_centered_sqnr_db"])
            for label, opts in VARIANTS.items():
                if label == "minmax":
                    continue
                out = tmp / f"{name}.{label}.q.onnx"
                t0 = time.perf_counter()
                rep = quantize(fpath, cpath, out, sqnr=False, **opts)
                row[f"seconds_{label}"] = round(time.perf_counter() - t0, 2)
                row[f"sqnr_db_{label}"], row[f"centered_sqnr_db_{label}"] = _sqnrs(fpath, out, held)
                row[f"steps_{label}"] = {k: v.get("seconds") for k, v in rep["steps"].items()}
                if "selection" in rep["steps"]:
                    row[f"chosen_{label}"] = rep["steps"]["selection"]["chosen"]
            out = tmp / f"{name}.ort.entropy.q.onnx"
            t0 = time.perf_counter()
            _ort_quantize(fpath, calib, inp, out, "entropy")
            row["ort_seconds_entropy"] = round(time.perf_counter() - t0, 2)
            row["ort_sqnr_db_entropy"], row["ort_centered_sqnr_db_entropy"] = _sqnrs(fpath, out, held)
            rows.append(row)
    return rows


def _only_quantized(qmodel, keep) -> "onnx.ModelProto":
    """The QDQ model with the int8 round trip of each activation tensor t removed unless
    keep(t) (weights stay int8): what that tensor's own quantization costs the output."""
    import onnx

    m = onnx.ModelProto()
    m.CopyFrom(qmodel)
    inits = {i.name for i in m.graph.initializer}
    q_of = {n.output[0]: n for n in m.graph.node if n.op_type == "QuantizeLinear" and n.input[0] not in inits}
    bypass = {n.output[0]: q_of[n.input[0]].input[0] for n in m.graph.node
              if n.op_type == "DequantizeLinear" and n.input[0] in q_of and not keep(q_of[n.input[0]].input[0])}
    dropped = {q.output[0] for q in q_of.values() if not keep(q.input[0])}
    outputs = {o.name for o in m.graph.output}
    nodes = []
    for n in m.graph.node:
        if n.output[0] in dropped or (n.op_type == "DequantizeLinear" and n.input[0] in dropped):
            continue
        for i, x in enumerate(n.input):
            n.input[i] = bypass.get(x, x)
        nodes.append(n)
    nodes += [onnx.helper.make_node("Identity", [src], [dq]) for dq, src in bypass.items() if dq in outputs]
    del m.graph.node[:]
    m.graph.node.extend(nodes)
    return m


def where_error(name: str, n_cal: int = 1000, n_held: int = 500, top: int = 6, **opts) -> dict:
    """Where a model's int8 output error comes from: held-out output SQNR of its QDQ model
    (quantize() with `opts`) with every activation int8, with int8 weights only, and with
    each activation tensor alone int8 (the `top` costliest)."""
    import onnx

    from edgevio.quant.quantize import quantize

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fpath, cpath, qpath = tmp / f"{name}.onnx", tmp / f"{name}.calib.npz", tmp / f"{name}.q.onnx"
        inp, shape = _export(name, fpath)
        fileio.write_npz(cpath, _data(inp, shape, n_cal, 0))
        held = _data(inp, shape, n_held, 1)
        quantize(fpath, cpath, qpath, sqnr=False, **opts)
        qmodel = onnx.load(str(qpath))
        inits = {i.name for i in qmodel.graph.initializer}
        acts = [n.input[0] for n in qmodel.graph.node if n.op_type == "QuantizeLinear" and n.input[0] not in inits]

        def score(keep):
            onnx.save(_only_quantized(qmodel, keep), str(tmp / "part.onnx"))
            return _sqnr(fpath, tmp / "part.onnx", held)
        alone = sorted((score(lambda t, a=a: t == a), a) for a in acts)
        return {"model": name, "options": opts, "all": _sqnr(fpath, qpath, held), "weights_only": score(lambda t: False),
                "inputs_only": score(lambda t: t == inp), "alone": alone[:top], "activations": len(acts)}


def format_where(r: dict) -> str:
    out = [f"{r['model']} ({', '.join(f'{k}={v}' for k, v in r['options'].items()) or 'defaults'}): held-out output SQNR "
           f"{r['all']:.2f} dB with all {r['activations']} activation tensors int8; int8 weights only {r['weights_only']:.2f} dB; "
           f"weights and the model input {r['inputs_only']:.2f} dB", "weights and one activation tensor int8, the costliest:"]
    out += [f"  {sq:8.2f} dB  {t}" for sq, t in r["alone"]]
    return "\n".join(out)


def format_methods(rows: list[dict]) -> str:
    out = ["| model | edgevio MinMax, int8 outputs | edgevio --bias-correction auto | that, --output-bits 8 | that + AdaRound "
           "| ORT MinMax | ORT Entropy | bias-correction auto - best ORT | it chose | output alone int8 / int16 "
           "| output spread |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        best = max(r["ort_sqnr_db_minmax"], r["ort_sqnr_db_entropy"])
        chosen = r.get("chosen_default") or {}
        picks = ", ".join(k.replace("_", " ") for k, v in chosen.items() if v) or "neither"
        cells = [f"{r[f'sqnr_db_{v}']} dB ({r[f'seconds_{v}']} s)" for v in VARIANTS]
        cells += [f"{r[f'ort_sqnr_db_{m}']} dB ({r[f'ort_seconds_{m}']} s)" for m in ("minmax", "entropy")]
        out.append(f"| {r['model']} | " + " | ".join(cells) + f" | {r['sqnr_db_default'] - best:+.2f} dB | {picks} "
                   f"| {r['cap_db_int8']} / {r['cap_db_int16']} dB | {r['output_spread']:.2g} |")
    out += ["", "| model | edgevio MinMax, int8 outputs | edgevio --bias-correction auto | that, --output-bits 8 | that + AdaRound "
                "| ORT MinMax | ORT Entropy | bias-correction auto - best ORT |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:  # the same models, the output's input-dependent part only
        best = max(r["ort_centered_sqnr_db_minmax"], r["ort_centered_sqnr_db_entropy"])
        cells = [f"{r[f'centered_sqnr_db_{v}']} dB" for v in VARIANTS]
        cells += [f"{r[f'ort_centered_sqnr_db_{m}']} dB" for m in ("minmax", "entropy")]
        out.append(f"| {r['model']} | " + " | ".join(cells) + f" | {r['centered_sqnr_db_default'] - best:+.2f} dB |")
    n = rows[0] if rows else {}
    out.append("")
    out.append("second table: SQNR of the output less its mean over the held-out samples (what the input does to it)")
    out.append(f"held-out output SQNR against float ({n.get('heldout_samples')} samples N(0,1), "
               f"{n.get('calibration_samples')} calibration samples shared by all), quantize wall seconds in brackets; "
               "output alone: the float model with only its output tensor quantized (calibration min/max); "
               "output spread: the float output's standard deviation over the held-out samples / its RMS "
               "(near 0: the output is nearly a constant, and SQNR scores only that constant's offset)")
    return "\n".join(out)


def _best_ms(run) -> float:
    """Best time of `run` in ms after one warm run: at least 7 runs and about 0.2 s of them
    (a small model's minimum over a handful of runs moves with the machine's noise)."""
    run()
    t0 = time.perf_counter()
    run()
    runs = max(7, min(500, int(0.2 / max(time.perf_counter() - t0, 1e-6))))
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def _ort_batch_session(qpath, threads: int | None = None):
    """onnxruntime's CPU session on the QDQ model with a free batch axis: its default
    thread count (one per core) unless `threads`."""
    import onnx
    import onnxruntime as ort

    from edgevio.quant.calibrate import batchable_model

    m = batchable_model(onnx.load(str(qpath)))
    so = ort.SessionOptions()
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
    return ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])


def format_rows(rows: list[dict]) -> str:
    out = ["| model | method | quantize s (edgevio / ORT) | held-out SQNR dB (edgevio / ORT) |", "|---|---|---|---|"]
    for r in rows:
        if "quantize_s_minmax" not in r:
            continue
        for m in ("minmax", "percentile"):
            out.append(f"| {r['model']} | {m} | {r[f'quantize_s_{m}']} / {r[f'ort_quantize_s_{m}']} | "
                       f"{r[f'sqnr_db_{m}']} / {r[f'ort_sqnr_db_{m}']} |")
        out.append(f"| {r['model']} | mse (with SQNR report) | {r['quantize_s_default']} / - | {r['sqnr_db_default']} / - |")
    out += ["", "| model | reference interpreter ms, batch 256 | onnxruntime ms (QDQ, default threads) | ratio (ORT time / ref time) "
                "| onnxruntime ms, 1 thread | ratio |", "|---|---|---|---|---|---|"]
    for r in rows:
        if "refint_ms_b256" in r:
            ref = r["refint_ms_b256"]
            out.append(f"| {r['model']} | {ref} | {r['ort_ms_b256']} | {r['ort_ms_b256'] / ref:.2f} "
                       f"| {r['ort1_ms_b256']} | {r['ort1_ms_b256'] / ref:.2f} |")
    for r in rows:
        ks = sorted(k for k in r if k.startswith("peak_rss"))
        if ks:
            a, b = (r[k] for k in sorted(ks, key=lambda k: int(k.rsplit("_", 1)[1])))
            out += ["", f"peak RSS of edgevio quantize ({r['model']}): {ks[0].rsplit('_', 1)[1]} samples {a} MiB, "
                        f"{ks[1].rsplit('_', 1)[1]} samples {b} MiB, ratio {b / a:.2f}"]
    return "\n".join(out)


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    if "--where" in sys.argv:  # python -m bench.quant_bench --where MODEL [--bias-correction-off]
        model = sys.argv[sys.argv.index("--where") + 1]
        opts = {"bias_correction": "off"} if "--bias-correction-off" in sys.argv else {}
        print(format_where(where_error(model, *((300, 100) if quick else (1000, 500)), **opts)))
    elif "--methods" in sys.argv:
        picked = sys.argv[sys.argv.index("--models") + 1].split(",") if "--models" in sys.argv else METHOD_MODELS
        print(format_methods(run_methods(quick, tuple(picked))))
    else:
        rows = run(quick)
        print(format_rows(rows))
        print()
        print(format_methods(run_methods(quick, minmax={r["model"]: r["minmax_versus_ort"] for r in rows
                                                        if "minmax_versus_ort" in r})))
