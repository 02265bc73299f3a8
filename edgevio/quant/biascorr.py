"""Empirical bias correction (Nagel et al., "Data-Free Quantization Through Weight
Equalization and Bias Correction", ICCV 2019, section 4.2, empirical form): the int8 weights
and the int8 input shift a layer's expected output per channel; measured on calibration
samples, that shift is subtracted from the layer's float bias before it is quantized.

Each layer on its own (layers.py): fake-quantized input through the int8 weights against
the float input through the float weights. A correction is kept only when it lowers the
layer's output error on held-back calibration samples it was not measured on.
"""

from __future__ import annotations

import time

import numpy as np

from edgevio.quant import calibrate, qdq
from edgevio.quant import layers as L


def correct_biases(layers: list[L.WeightLayer], inputs: dict[str, np.ndarray], consts, per_tensor: bool,
                   fixed: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """bias name -> corrected float bias, and per layer the report record. `fixed` holds
    learned int8 weights (AdaRound) that replace nearest rounding."""
    biases, records = {}, {}
    with L.one_thread():
        for layer in layers:
            _correct(layer, inputs, consts, per_tensor, fixed, biases, records)
    return biases, records


def _correct(layer, inputs, consts, per_tensor, fixed, biases, records) -> None:
    import torch

    node = layer.node
    if not qdq.has_const_bias(node, consts):
        records[node.name] = {"kept": False, "why": "no constant bias"}
        return
    t0 = time.perf_counter()
    w_np = np.array(consts[layer.weight], dtype=np.float32)
    q = fixed[layer.weight][1] if layer.weight in fixed else qdq.round_weight(w_np, layer.scale, layer.axis, per_tensor)
    s = layer.scale.reshape(qdq.scale_shape(w_np, layer.axis, per_tensor))
    f = L.forward(node)
    w = torch.from_numpy(w_np)
    wq = torch.from_numpy(q.astype(np.float32) * s)
    xf = torch.from_numpy(inputs[node.input[0]])
    b = np.asarray(consts[node.input[2]], dtype=np.float64).reshape(-1)
    fit, val = L.split(len(xf))
    with torch.no_grad():
        dims = None
        shift = np.zeros_like(b)
        count = 0
        ref_val, est_val = [], []
        for part, rows in (("fit", fit), ("val", val)):
            for i in range(0, len(rows), 256):
                xs = xf[torch.from_numpy(rows[i:i + 256])]
                ref = f(xs, w).double()
                est = f(L.fake_quant(xs, layer.qp_in), wq).double()
                d = est - ref
                cd = layer.channel_dim % d.dim()
                dims = [k for k in range(d.dim()) if k != cd]
                if part == "fit":
                    shift += d.sum(dim=dims).numpy().reshape(-1)
                    count += d.numel() // d.shape[cd]
                else:
                    ref_val.append(torch.movedim(ref, cd, -1).reshape(-1, d.shape[cd]))
                    est_val.append(torch.movedim(est, cd, -1).reshape(-1, d.shape[cd]))
        shift /= max(count, 1)
        ref_v = torch.cat(ref_val) + torch.from_numpy(b)
        est_v = torch.cat(est_val) + torch.from_numpy(b)
        sig = float((ref_v ** 2).sum())
        before = float(((est_v - ref_v) ** 2).sum())
        after = float(((est_v - torch.from_numpy(shift) - ref_v) ** 2).sum())
    kept = after < before
    if kept:
        biases[node.input[2]] = (b - shift).astype(np.asarray(consts[node.input[2]]).dtype).reshape(np.shape(consts[node.input[2]]))
    records[node.name] = {"sqnr_before_db": L.sqnr_db(sig, before), "sqnr_after_db": L.sqnr_db(sig, after if kept else before),
                          "kept": bool(kept), "max_shift": float(np.abs(shift).max()) if kept else 0.0,
                          "seconds": round(time.perf_counter() - t0, 3)}


def output_heads(model, carried: dict[str, bool], consts) -> dict[str, tuple[int, list[str], list]]:
    """Graph output -> (axis, parts, layers): a weight layer with a constant bias writing the
    output itself, or a Concat of parts of which some are such layers (seed000's pose
    increment: the position head's Gemm next to the rotation's Add), each used only there.
    A layer is None where a part is something else."""
    from edgevio.onnxutil import attr

    outputs = [o.name for o in model.graph.output]
    producer = {o: n for n in model.graph.node for o in n.output if o}
    uses: dict[str, int] = {}
    for n in model.graph.node:
        for i in n.input:
            uses[i] = uses.get(i, 0) + 1

    def head(node) -> bool:
        return node is not None and carried.get(node.name, False) and qdq.has_const_bias(node, consts)

    out = {}
    for t in outputs:
        p = producer.get(t)
        if head(p):
            out[t] = (1 if p.op_type == "Conv" else -1, [t], [p])
        elif p is not None and p.op_type == "Concat" and carried.get(p.name):
            nodes = [producer.get(i) if head(producer.get(i)) and uses.get(i) == 1 else None for i in p.input]
            if any(nodes):
                out[t] = (attr(p, "axis", 0), list(p.input), nodes)
    return out


def correct_outputs(model, carried: dict[str, bool], consts, build, data: dict[str, np.ndarray],
                    batch: int = 64) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """Network-level form, for the weight layers that write a graph output (output_heads):
    the mean error the whole int8 network leaves there per output channel (what every int8
    tensor before the layer adds up to; the layer-by-layer form above sees only the layer's
    own input and weights) is measured with the QDQ model on 4/5 of `data` and subtracted
    from the layer's float bias; kept per output only if the int8 output's error on the
    other fifth drops. `build(consts)` is the QDQ model with those constants. Returns bias
    name -> corrected float bias, and per layer the report record."""
    heads = output_heads(model, carried, consts)
    if not heads:
        return {}, {}
    t0 = time.perf_counter()
    names = sorted(heads)
    parts = sorted({p for t in names for p in heads[t][1]} - set(names))
    fit, val = L.split(len(next(iter(data.values()))))
    fit_d = {k: v[fit] for k, v in data.items()}
    val_d = {k: v[val] for k, v in data.items()}
    qmodel = build(consts)
    # the QDQ model's value before the output's own int8 rounding (qdq names it <output>_float)
    total, count, sizes, rank = dict.fromkeys(names), dict.fromkeys(names, 0), {}, {}
    for fo, qo in zip(calibrate.BatchRunner(model, names + parts, batch).run(fit_d),
                      calibrate.BatchRunner(qmodel, [t + "_float" for t in names], batch).run(fit_d)):
        for t in names:
            d = qo[t + "_float"].astype(np.float64) - fo[t].astype(np.float64)
            axis = heads[t][0] % d.ndim
            sizes[t], rank[t] = [fo[p].shape[axis] for p in heads[t][1]], d.ndim
            rows = np.moveaxis(d, axis, -1).reshape(-1, d.shape[axis])
            total[t] = rows.sum(axis=0) if total[t] is None else total[t] + rows.sum(axis=0)
            count[t] += len(rows)
    biases: dict[str, dict[str, np.ndarray]] = {}
    for t in names:
        axis, _, nodes = heads[t]
        axis %= rank[t]  # a Concat's parts have the output's rank
        shift = total[t] / max(count[t], 1)
        biases[t] = {}
        for n, part in zip(nodes, np.split(shift, np.cumsum(sizes[t])[:-1])):
            b = np.asarray(consts[n.input[2]]) if n is not None else None
            # the layer's channels must be the concatenated axis, one bias per channel
            if b is None or b.size != len(part) or axis != (1 if n.op_type == "Conv" else rank[t] - 1):
                continue
            biases[t][n.input[2]] = (b.astype(np.float64).reshape(-1) - part).astype(b.dtype).reshape(b.shape)
    trial = {k: v for per in biases.values() for k, v in per.items()}
    before = _output_errors(model, qmodel, names, val_d, batch)
    after = _output_errors(model, build({**consts, **trial}), names, val_d, batch) if trial else before
    kept, records = {}, {}
    secs = round(time.perf_counter() - t0, 3)
    for t in names:
        sig, err_b = before[t]
        ok = bool(biases[t]) and after[t][1] < err_b
        if ok:
            kept.update(biases[t])
        for n in heads[t][2]:
            if n is not None and n.input[2] in biases[t]:
                records[n.name] = {"output": t, "sqnr_before_db": L.sqnr_db(sig, err_b),
                                   "sqnr_after_db": L.sqnr_db(sig, after[t][1] if ok else err_b), "kept": ok,
                                   "seconds": secs}
    return kept, records


def _output_errors(model, qmodel, names, data, batch) -> dict[str, tuple[float, float]]:
    """Per graph output: signal energy of the float model and squared error of the int8 one."""
    acc = {t: [0.0, 0.0] for t in names}
    for fo, qo in zip(calibrate.BatchRunner(model, names, batch).run(data),
                      calibrate.BatchRunner(qmodel, names, batch).run(data)):
        for t in names:
            f = fo[t].astype(np.float64)
            acc[t][0] += float(np.sum(f * f))
            acc[t][1] += float(np.sum((qo[t].astype(np.float64) - f) ** 2))
    return {t: (s, e) for t, (s, e) in acc.items()}
