"""`edgevio quantize`: float ONNX + calibration .npz -> QDQ int8 ONNX plus a report.

prepare (fold, BN, clean) -> cross-layer equalization (equalize.py) -> decide which nodes
int8 carries -> streaming calibration -> quantization parameters (qdq rules; --method auto
picks each tensor's range method on held-back samples) -> AdaRound (adaround.py) and bias
correction (biascorr.py) of the weight layers -> QDQ graph -> per-layer SQNR of the QDQ
model against the float model on the calibration set (streamed too). Equalization and
bias correction on "auto" are used when they raise output SQNR on held-back calibration
samples (heldback_sqnr).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from edgevio import fileio
from edgevio.errors import UserError
from edgevio.onnxutil import graph_inputs, initializers, load_model, producers_consumers, set_input_shapes
from edgevio.quant import adaround, biascorr, calibrate, equalize, layers, qdq
from edgevio.quant.prepare import prepare

DEFAULT_METHOD = "minmax"
DEFAULT_PERCENTILE = 99.99
DEFAULT_OUTPUT_BITS = 16
OUTPUT_BITS = (8, 16)


def _name_nodes(model: onnx.ModelProto) -> None:
    seen = set()
    for i, node in enumerate(model.graph.node):
        name = node.name or f"{node.op_type}_{i}"
        while name in seen:
            name = f"{name}_{i}"
        node.name = name
        seen.add(name)


def plan(model: onnx.ModelProto, shapes, const_vals: dict) -> tuple[dict[str, bool], dict[str, str], list[str]]:
    """Which nodes int8 carries, why the others stay float, and the tensors to calibrate."""
    consts = set(const_vals)
    carried, reasons, tensors = {}, {}, []
    for node in model.graph.node:
        why = qdq.why_not_quantizable(node, const_vals, shapes)
        float_in = [i for i in node.input if i and i not in consts]
        if why is None and not float_in:
            why = "has no runtime input"
        carried[node.name] = why is None
        if why is not None:
            reasons[node.name] = why
            continue
        for t in float_in + [o for o in node.output if o]:
            if t not in tensors:
                tensors.append(t)
    return carried, reasons, tensors


def auto_methods(model: onnx.ModelProto, tensors: list[str], data: dict[str, np.ndarray], percentile: float,
                 batch: int) -> dict[str, str]:
    """--method auto: per tensor, the range method chosen on held-back samples of `data`."""
    fit, val = layers.split(len(next(iter(data.values()))))
    fit_s = calibrate.collect(model, tensors, {k: v[fit] for k, v in data.items()}, "auto", batch)
    val_s = calibrate.collect(model, tensors, {k: v[val] for k, v in data.items()}, "auto", batch)
    return calibrate.choose_methods(fit_s, val_s, percentile)


def assign_qparams(model: onnx.ModelProto, carried: dict[str, bool], stats, method: str, percentile: float,
                   methods: dict[str, str] | None = None):
    """`methods` (--method auto) names each tensor's range method."""
    ranges = {t: calibrate.range_for(s, methods[t] if methods else method, percentile) for t, s in stats.items()}
    qp = {t: qdq.qparams_from_range(*r, what=f"tensor {t!r}") for t, r in ranges.items()}
    producer, consumers = producers_consumers(model)
    outputs = {o.name for o in model.graph.output}
    fused: dict[str, str] = {}  # producer output -> the Relu/Clip output whose range it takes
    for node in model.graph.node:
        if not carried.get(node.name):
            continue
        op = node.op_type
        if op in ("Relu", "Clip"):
            x = node.input[0]
            prod = producer.get(x)
            if prod is not None and carried.get(prod.name) and prod.op_type in qdq.FUSABLE_PRODUCERS \
                    and len(consumers.get(x, [])) == 1 and x not in outputs:
                qp[x] = qp[node.output[0]]
                fused[x] = node.output[0]
    _mask_ranges(model, carried, consumers, ranges, qp)
    # data movement keeps its input's parameters (in graph order, so chains propagate)
    for node in model.graph.node:
        if carried.get(node.name) and node.op_type in qdq.SAME_QPARAMS:
            for o in node.output:
                if o:
                    qp[o] = qp[node.input[0]]
                    ranges[o] = ranges[node.input[0]]
    return qp, ranges, fused


# An additive attention mask (rewrite's finite-mask: 0 and -1e4) would stretch its sum's range
# to -1e4, leaving the scores no int8 levels. Its sum gets the scores' range instead, widened
# down by MASK_MARGIN: a masked score saturates there, at least that far below its row's
# maximum, where exp(-12) * 2^16 < 0.5 puts it at 0 in the integer softmax's table.
MASK_MARGIN = 12.0


def _mask_ranges(model, carried, consumers, ranges, qp) -> None:
    from edgevio.graph.rewrite import MASK_VALUE

    inits = initializers(model)
    for node in model.graph.node:
        if node.op_type != "Add" or not carried.get(node.name) or node.output[0] not in ranges:
            continue
        const = [i for i in node.input if i in inits]
        other = [i for i in node.input if i not in inits]
        users = consumers.get(node.output[0], [])
        if len(const) != 1 or len(other) != 1 or other[0] not in ranges or not users \
                or any(u.op_type != "Softmax" for u in users):
            continue
        if float(np.min(inits[const[0]])) > -MASK_VALUE / 10:
            continue
        lo, hi = ranges[other[0]]
        ranges[node.output[0]] = (lo - MASK_MARGIN, hi)
        qp[node.output[0]] = qdq.qparams_from_range(lo - MASK_MARGIN, hi, what=f"tensor {node.output[0]!r}")


def measure_sqnr(float_model, qdq_model, tensors: list[str], data: dict[str, np.ndarray], batch: int = 64):
    """Per tensor SQNR (dB) of the QDQ model's dequantized value against the float value."""
    graph_outs = {o.name for o in float_model.graph.output}
    inputs = {vi.name for vi in graph_inputs(float_model)}
    inner = [t for t in tensors if t not in inputs]
    q_names = [t if t in graph_outs else t + "_dequantized" for t in inner]
    fr = calibrate.BatchRunner(float_model, inner, batch)
    qr = calibrate.BatchRunner(qdq_model, q_names, batch)
    sig = dict.fromkeys(inner, 0.0)
    noise = dict.fromkeys(inner, 0.0)
    for fo, qo in zip(fr.run(data), qr.run(data)):
        for t, qn in zip(inner, q_names):
            f = fo[t].astype(np.float64)
            d = f - qo[qn].astype(np.float64)
            sig[t] += float(np.sum(f * f))
            noise[t] += float(np.sum(d * d))
    return {t: layers.sqnr_db(sig[t], noise[t]) for t in inner}


HELDBACK_SAMPLES = 2048


def widen_outputs(model, carried, qparams, ranges, output_bits: int):
    """--output-bits 16: the int16 tensors (qdq.int16_tensors), their symmetric int16
    qparams put into `qparams`, and the graph outputs left int8 with the reason."""
    if output_bits == 8:
        return set(), {}
    wide, kept = qdq.int16_tensors(model, carried, qparams)
    for t in wide:
        qparams[t] = qdq.qparams16_from_range(*ranges[t], what=f"tensor {t!r}")
    return set(wide), kept


def _corrected_biases(model, carried, qparams, consts, per_tensor, calib, n, shapes, batch, fixed=None):
    wl = layers.weight_layers(model, carried, qparams, consts, per_tensor)
    inputs = layers.layer_inputs(model, wl, calib, n, shapes, batch)
    return biascorr.correct_biases(wl, inputs, consts, per_tensor, fixed or {})


def _shapes(model: onnx.ModelProto) -> dict[str, tuple[int, ...]]:
    return {vi.name: tuple(d.dim_value for d in vi.type.tensor_type.shape.dim)
            for vi in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output)}


def heldback_sqnr(model: onnx.ModelProto, calib, n: int, method: str, percentile: float, per_tensor: bool,
                  batch: int, bias_correction: bool, path: str = "the calibration data", output_bits: int = 8) -> float:
    """Worst output SQNR (dB) of `model` quantized (ranges, and bias correction when asked)
    from 4/5 of the calibration samples, measured on the other fifth: how a choice
    generalizes, not how well it fits the samples it was made on."""
    data = layers.spaced_subset(calib, n, HELDBACK_SAMPLES)
    fit, val = layers.split(len(next(iter(data.values()))))
    fit_d = {k: v[fit] for k, v in data.items()}
    val_d = {k: v[val] for k, v in data.items()}
    shapes = _shapes(model)
    consts = {i.name: onnx.numpy_helper.to_array(i) for i in model.graph.initializer}
    carried, _, tensors = plan(model, shapes, consts)
    stats = calibrate.collect(model, tensors, fit_d, method, batch, path=path)
    methods = auto_methods(model, tensors, fit_d, percentile, batch) if method == "auto" else None
    qparams, ranges, _ = assign_qparams(model, carried, stats, method, percentile, methods)
    wide, _ = widen_outputs(model, carried, qparams, ranges, output_bits)
    if bias_correction:
        biases, _ = _corrected_biases(model, carried, qparams, consts, per_tensor, fit_d, len(fit), shapes, batch)
        consts = {**consts, **biases}
        heads, _ = biascorr.correct_outputs(
            model, carried, consts, lambda c: qdq.build_qdq_model(model, carried, qparams, c, per_tensor, wide=wide),
            fit_d, batch)
        consts = {**consts, **heads}
    qmodel = qdq.build_qdq_model(model, carried, qparams, consts, per_tensor, wide=wide)
    outs = [o.name for o in model.graph.output if o.name in tensors]
    sq = measure_sqnr(model, qmodel, outs, val_d, batch)
    return min(sq.values()) if sq else float("inf")


def quantize(model_path: str | Path, calib_path: str | Path, out_path: str | Path, method: str = DEFAULT_METHOD,
             percentile: float = DEFAULT_PERCENTILE, per_tensor: bool = False, batch: int = 64,
             sqnr: bool = True, input_shapes: dict[str, tuple[int, ...]] | None = None, equalization: str = "off",
             adaround_iters: int = 0, bias_correction: str = "auto",
             output_bits: int = DEFAULT_OUTPUT_BITS) -> dict[str, Any]:
    """Quantize `model_path` with the calibration set; write the QDQ model atomically; return the report.
    `input_shapes` fixes the dynamic dimensions of the named inputs first (--input-shape);
    `output_bits` 16 makes the graph outputs int16 where their producers allow (qdq.int16_tensors)."""
    t0 = time.perf_counter()
    if method not in calibrate.METHODS:
        raise UserError(f"calibration method {method!r} is not one of {', '.join(calibrate.METHODS)}.")
    for what, v in (("equalization", equalization), ("bias correction", bias_correction)):
        if v not in ("auto", "on", "off"):
            raise UserError(f"{what} {v!r} is not one of auto, on, off.")
    if output_bits not in OUTPUT_BITS:
        raise UserError(f"output bits {output_bits} is not one of 8, 16.")
    if adaround_iters < 0:
        raise UserError(f"AdaRound iterations {adaround_iters} must be 0 (off) or more.")
    if not 50.0 < percentile <= 100.0:
        raise UserError(f"percentile {percentile} must be in (50, 100].")
    fileio.check_writable(out_path)  # before the work, not after it
    source = Path(model_path).name
    model = load_model(model_path, "model")
    if any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in model.graph.node):
        raise UserError(f"{source} already contains QuantizeLinear/DequantizeLinear nodes: it is quantized already.")
    passed = [o.name for o in model.graph.output if o.name in {vi.name for vi in graph_inputs(model)}]
    if passed:  # no node writes it, so no int8 pair can stand before it (and the lowering refuses it)
        raise UserError(f"{source}: model output {passed[0]!r} is also a model input, which the firmware would only "
                        "copy; remove it from the graph outputs.")
    model = set_input_shapes(model, input_shapes or {}, source)
    calib = fileio.open_npz_lazy(calib_path, "calibration")  # read batch by batch: flat memory
    prepared, prep_stats = prepare(model, source)
    _name_nodes(prepared)
    n = calibrate.check_calibration(prepared, calib, str(calib_path))
    steps: dict[str, Any] = {}
    eq_model = None
    if equalization != "off":  # before calibration: every range below is the equalized model's
        t1 = time.perf_counter()
        eq_model, recs = equalize.equalize(prepared, calib, batch)
        if not any(r["rescaled"] for r in recs):
            eq_model = None
        steps["equalization"] = {"pairs": recs, "seconds": round(time.perf_counter() - t1, 3)}
    # "auto": the combination with the best output SQNR on held-back calibration samples (the
    # equalization's noise prediction ignores clipping on unseen data, where after it many
    # channels sit at the range's edge; bias correction can fit the samples it was measured on)
    eq_opts = {"on": [True], "off": [False], "auto": [False, True]}[equalization if eq_model is not None else "off"]
    bc_opts = {"on": [True], "off": [False], "auto": [False, True]}[bias_correction]
    if len(eq_opts) * len(bc_opts) > 1:
        t1 = time.perf_counter()
        trials = []
        for eq in eq_opts:
            for bc in bc_opts:
                sq = heldback_sqnr(eq_model if eq else prepared, calib, n, method, percentile, per_tensor, batch, bc,
                                   path=str(calib_path), output_bits=output_bits)
                trials.append({"equalization": eq, "bias_correction": bc, "heldback_sqnr_db": sq})
        best = max(trials, key=lambda t: (t["heldback_sqnr_db"], -t["equalization"] - t["bias_correction"]))
        steps["selection"] = {"trials": trials, "chosen": {k: best[k] for k in ("equalization", "bias_correction")},
                              "seconds": round(time.perf_counter() - t1, 3)}
        use_eq, use_bc = best["equalization"], best["bias_correction"]
    else:
        use_eq, use_bc = eq_opts[0], bc_opts[0]
    if "equalization" in steps:
        steps["equalization"]["kept"] = use_eq
    if use_eq:
        prepared = eq_model
    shapes = _shapes(prepared)
    consts = {i.name: onnx.numpy_helper.to_array(i) for i in prepared.graph.initializer}
    carried, reasons, tensors = plan(prepared, shapes, consts)
    stats = calibrate.collect(prepared, tensors, calib, method, batch, path=str(calib_path))
    methods = None
    if method == "auto":
        t1 = time.perf_counter()
        methods = auto_methods(prepared, tensors, layers.spaced_subset(calib, n, HELDBACK_SAMPLES), percentile, batch)
        steps["range_methods"] = {"seconds": round(time.perf_counter() - t1, 3),
                                  "count": {m: sum(v == m for v in methods.values()) for m in calibrate.RANGE_METHODS}}
    qparams, ranges, fused = assign_qparams(prepared, carried, stats, method, percentile, methods)
    wide, kept_int8 = widen_outputs(prepared, carried, qparams, ranges, output_bits)
    fixed: dict = {}
    weight_consts = consts
    if adaround_iters > 0 or use_bc:
        t1 = time.perf_counter()
        wl = layers.weight_layers(prepared, carried, qparams, consts, per_tensor)
        inputs = layers.layer_inputs(prepared, wl, calib, n, shapes, batch)
        steps["layer_inputs"] = {"seconds": round(time.perf_counter() - t1, 3),
                                 "samples": len(next(iter(inputs.values()))) if inputs else 0}
        if adaround_iters > 0:
            t1 = time.perf_counter()
            fixed, recs = adaround.adaround(wl, inputs, consts, per_tensor, adaround_iters)
            steps["adaround"] = {"seconds": round(time.perf_counter() - t1, 3), "layers": recs}
        if use_bc:
            t1 = time.perf_counter()
            biases, recs = biascorr.correct_biases(wl, inputs, consts, per_tensor, fixed)
            weight_consts = {**consts, **biases}
            steps["bias_correction"] = {"seconds": round(time.perf_counter() - t1, 3), "layers": recs}
    if use_bc:  # then the mean error the whole int8 network leaves at each output it can reach
        t1 = time.perf_counter()
        heads, recs = biascorr.correct_outputs(
            prepared, carried, weight_consts,
            lambda c: qdq.build_qdq_model(prepared, carried, qparams, c, per_tensor, fixed, wide),
            layers.spaced_subset(calib, n, HELDBACK_SAMPLES), batch)
        weight_consts = {**weight_consts, **heads}
        steps["output_bias_correction"] = {"seconds": round(time.perf_counter() - t1, 3), "layers": recs}
    qmodel = qdq.build_qdq_model(prepared, carried, qparams, weight_consts, per_tensor, fixed, wide)
    try:
        onnx.checker.check_model(qmodel)
    except Exception as exc:  # a bug of ours, not the user's input: say so plainly
        raise RuntimeError(f"edgevio produced an invalid QDQ model: {exc}") from exc
    data = qmodel.SerializeToString(deterministic=True)
    fileio.write_bytes(out_path, data)
    t_quant = time.perf_counter() - t0
    sq = measure_sqnr(prepared, qmodel, tensors, calib, batch) if sqnr else {}
    layer_out = {}
    fused_away = set(fused.values())
    for node in prepared.graph.node:
        out = node.output[0]
        if not carried.get(node.name) or out not in sq or out in fused_away:
            continue
        if out in fused:  # Conv+Relu: judge the pair by the activation's output
            act = next(n for n in prepared.graph.node if n.output[0] == fused[out])
            layer_out[node.name] = {"op": f"{node.op_type}+{act.op_type}", "output": fused[out], "sqnr_db": sq[fused[out]]}
        else:
            layer_out[node.name] = {"op": node.op_type, "output": out, "sqnr_db": sq[out]}
    op_of = {n.name: n.op_type for n in prepared.graph.node}
    report = {
        "model": source,
        "output": Path(out_path).name,
        "method": method,
        "percentile": percentile if method == "percentile" else None,
        "weights": "per-tensor" if per_tensor else "per-channel",
        "calibration_samples": n,
        "prepare": prep_stats,
        "nodes": len(prepared.graph.node),
        "quantized_nodes": sum(carried.values()),
        "float_nodes": [{"node": k, "op": op_of[k], "reason": v} for k, v in reasons.items()],
        "tensors": {t: {"range": [float(ranges[t][0]), float(ranges[t][1])], "scale": qparams[t].scale,
                        **({"range_method": methods[t]} if methods and t in methods else {}),
                        "zero_point": qparams[t].zero_point, "bits": 16 if t in wide else 8,
                        "sqnr_db": sq.get(t)} for t in tensors},
        "layers": layer_out,
        "output_sqnr_db": {o.name: sq.get(o.name) for o in prepared.graph.output},
        "output_bits": output_bits,
        "int16_outputs": [o.name for o in prepared.graph.output if o.name in wide],
        "int8_outputs": {k: v for k, v in kept_int8.items()},
        "steps": steps,
        "seconds": round(t_quant, 3),
    }
    return report


def _db(v) -> str:
    return "inf" if v in (None, float("inf")) else f"{v:.1f}"


def format_steps(steps: dict[str, Any], per_layer: bool = True) -> list[str]:
    """What equalization, the held-back selection, AdaRound and bias correction did, and their
    time; per_layer=False: one line per step, without its pairs and layers."""
    lines = []
    rm = steps.get("range_methods")
    if rm is not None:
        lines.append("range per tensor chosen on held-back samples: " + ", ".join(f"{m} {c}" for m, c in rm["count"].items())
                     + f" ({rm['seconds']:.1f} s)")
    eq = steps.get("equalization")
    if eq is not None:
        done = [p for p in eq["pairs"] if p.get("rescaled")]
        lines.append(f"equalization: {len(done)}/{len(eq['pairs'])} pairs rescaled, "
                     f"{'kept' if eq.get('kept') else 'not kept'} ({eq['seconds']:.1f} s)")
        for p in done if per_layer else []:
            lines.append(f"  {p['first'][:34]} -> {p['second'][:34]}: channel range ratio "
                         f"{p['channel_range_ratio_before']:.1f} -> {p['channel_range_ratio_after']:.1f}, "
                         f"predicted noise {p['predicted_noise_db']:+.1f} dB")
    sel = steps.get("selection")
    if sel is not None:
        tried = ", ".join(f"eq {'on' if t['equalization'] else 'off'}/bc {'on' if t['bias_correction'] else 'off'} "
                          f"{_db(t['heldback_sqnr_db'])}" for t in sel["trials"])
        lines.append(f"held-back output SQNR dB: {tried} ({sel['seconds']:.1f} s)")
    for key, title in (("adaround", "AdaRound"), ("bias_correction", "bias correction"),
                       ("output_bias_correction", "output bias correction (whole network's mean error)")):
        st = steps.get(key)
        if st is None:
            continue
        kept = [k for k, v in st["layers"].items() if v.get("kept")]
        lines.append(f"{title}: kept on {len(kept)}/{len(st['layers'])} layers ({st['seconds']:.1f} s)"
                     + ("; layer SQNR dB on held-back samples, before -> after:" if per_layer else ""))
        for k, v in st["layers"].items() if per_layer else []:
            if "sqnr_before_db" in v:
                lines.append(f"  {k[:40]:40s} {_db(v['sqnr_before_db']):>6s} -> {_db(v['sqnr_after_db']):>6s}"
                             f"{'' if v['kept'] else ' (not kept)'}  {v['seconds']:.2f} s")
    return lines


def format_report(r: dict[str, Any], top: int | None = None) -> str:
    """The summary and the per-layer table: every layer, or (top=N) the N of lowest SQNR in
    graph order, or (top=0) none; the methods' per-layer lines only with every layer."""
    lines = [f"{r['model']} -> {r['output']}: {r['quantized_nodes']}/{r['nodes']} nodes int8, method {r['method']}, "
             f"{r['weights']} weights, {r['calibration_samples']} calibration samples"]
    p = r["prepare"]
    lines.append(f"prepare: {p['folded_constants']} constants folded, {p['folded_batchnorm']} BatchNorm folded, "
                 f"{p['removed_passthrough']} pass-through removed, {p['simplified_arith']} arith simplified")
    layers = list(r["layers"].items())
    if top is not None:
        def key(item):
            v = item[1]["sqnr_db"]
            return (float("inf") if v is None else v, item[0])
        keep = {name for name, _ in sorted(layers, key=key)[:top]}
        shown = [item for item in layers if item[0] in keep]
    else:
        shown = layers
    if shown:
        lines.append(f"{'layer':40s} {'op':18s} {'scale':>10s} {'zp':>5s} {'SQNR dB':>8s}")
    for name, layer in shown:
        t = r["tensors"][layer["output"]]
        sq = "inf" if layer["sqnr_db"] in (None, float("inf")) else f"{layer['sqnr_db']:.1f}"
        lines.append(f"{name[:40]:40s} {layer['op']:18s} {t['scale']:10.3g} {t['zero_point']:5d} {sq:>8s}")
    if len(shown) < len(layers):
        lines.append(f"({len(layers) - len(shown)} of {len(layers)} layers not shown"
                     + (f"; these are the {len(shown)} of lowest SQNR" if shown else "") + ")")
    lines += format_steps(r.get("steps", {}), per_layer=top is None)  # --top / --quiet: the steps' summaries only
    wide = set(r.get("int16_outputs", []))
    for name, v in r["output_sqnr_db"].items():
        bits = " (int16)" if name in wide else ""
        lines.append(f"output {name}{bits}: SQNR {v:.1f} dB" if v is not None else f"output {name}: float (not quantized)")
    for name, why in r.get("int8_outputs", {}).items():
        lines.append(f"output {name} stays int8 with --output-bits 16: {why}")
    if r["float_nodes"]:
        lines.append(f"left in float ({len(r['float_nodes'])}): later stages will flag these:")
        for f in r["float_nodes"]:
            lines.append(f"  {f['node']} ({f['op']}): {f['reason']}")
    return "\n".join(lines)
