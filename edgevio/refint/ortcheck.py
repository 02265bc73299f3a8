"""The reference interpreter against onnxruntime on the same QDQ model, in terms that hold
for int16 graph outputs too.

onnxruntime runs a QDQ model's ops on dequantized float32 values; the integer program
rounds once per requantization. They agree within 1 LSB on every int8 step fed the same
inputs, and so on whole int8 models; but one int8 LSB upstream of an int16 output (y's scale
often 256x finer, and far finer where a sub cancels two large operands) is worth thousands
of its LSB. So: each step is compared on onnxruntime's own inputs (isolated_steps), and an
int16 output end to end within int16_output_tolerance.

    python -m bench.ort_agreement   # the figures of docs/architecture.md "Rounding"
"""

from __future__ import annotations

import numpy as np
import onnx

from edgevio.lower.program import Program
from edgevio.refint.interpreter import _compiled, _const_env, _execute

F32_U = 2.0 ** -24  # float32's unit roundoff


def _ort_run(model: onnx.ModelProto, inputs: dict[str, np.ndarray], names: list[str]) -> dict[str, np.ndarray]:
    """onnxruntime per sample (basic optimizations: QDQ semantics, no int8 kernel fusion)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    so.log_severity_level = 3
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    n = len(next(iter(inputs.values())))
    rows = [sess.run(names, {k: v[i:i + 1] for k, v in inputs.items()}) for i in range(n)]
    return {k: np.concatenate([r[j] for r in rows]) for j, k in enumerate(names)}


def isolated_steps(qpath, prog: Program, data, rounding: str | None = None):
    """Feed each step onnxruntime's own int8 (int16) inputs: the kernel-level cross-check.
    Returns {step name: (the step, onnxruntime's tensors, the reference's output)}."""
    model = onnx.load(str(qpath))
    names = [t for t, v in prog.tensors.items() if v.kind != "const"]
    have = {o.name for o in model.graph.output}
    elem = {"int8": onnx.TensorProto.INT8, "int16": onnx.TensorProto.INT16}
    model.graph.output.extend(onnx.helper.make_tensor_value_info(t, elem[prog.tensors[t].dtype], None)
                              for t in names if t not in have)
    got = _ort_run(model, data, names)
    n = len(next(iter(data.values())))
    results = {}
    for step in prog.steps:
        ins = [i for i in step.inputs if prog.tensors[i].kind != "const"]
        sub = Program(prog.tensors, [step], ins, step.outputs, prog.consts, rounding or prog.rounding)
        env = _const_env(prog)
        env.update({i: got[i] for i in ins})
        _execute(env, n, _compiled(sub))
        out = step.outputs[0]
        results[step.name] = (step, got, env[out].reshape(got[out].shape))
    return results


def differences(prog: Program, ort_tensors: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per tensor, per sample, the max |reference - onnxruntime| in LSB (ref: run_program keep_all)."""
    return {t: np.abs(ref[t].reshape(len(v), -1).astype(np.int32) - v.reshape(len(v), -1).astype(np.int32)).max(axis=1)
            for t, v in ort_tensors.items() if t in ref}


def _real_multipliers(m, s) -> np.ndarray:
    return np.asarray(m, dtype=np.float64) * np.exp2(np.asarray(s, dtype=np.float64) - 31)


def _xmax(t) -> float:
    """The largest |x - zero point| * scale an int8 tensor holds."""
    return max(abs(-128 - t.zero_point), abs(127 - t.zero_point)) * t.scale


def int16_output_tolerance(prog: Program, out: str, diffs: dict[str, np.ndarray]) -> np.ndarray:
    """Per sample, how many LSB an int16 output may differ from onnxruntime's end to end:
    1 (the two roundings) plus onnxruntime's float32 error in the step that writes it (large
    only where y's scale is far finer than the operands', e.g. a sub cancelling two large
    values) plus what the int8 inputs of that step, as far as they differ (diffs: tensor ->
    per-sample max |difference| in LSB), move it by: an int8 LSB upstream is worth
    s_x / s_y int16 LSB, thousands at a 256x finer output scale."""
    by_output = {s.outputs[0]: s for s in prog.steps}
    step = by_output[out]
    zero = np.zeros_like(next(iter(diffs.values())), dtype=np.float64)
    d = lambda t: diffs.get(t, zero).astype(np.float64)  # noqa: E731  (a constant operand: 0)
    ys = prog.tensors[out].scale
    if step.op == "reshape":
        return int16_output_tolerance(prog, step.inputs[0], diffs)
    if step.op == "concat":  # each input requantized to y's scale: the worst input
        parts = [int16_output_tolerance(prog, x, diffs) if prog.tensors[x].dtype == "int16"
                 else 1.0 + F32_U * 2 * _xmax(prog.tensors[x]) / ys + d(x) * prog.tensors[x].scale / ys
                 for x in step.inputs]
        return np.max(parts, axis=0)
    if step.op in ("fc", "conv"):
        w = prog.consts[step.consts["weight"]]
        rows = np.abs(w.astype(np.float64)).reshape(w.shape[0], -1)
        gain = float((rows.sum(axis=1) * _real_multipliers(prog.consts[step.consts["multiplier"]],
                                                            prog.consts[step.consts["shift"]])).max())
        x = prog.tensors[step.inputs[0]]
        xmax = _xmax(x) / x.scale
        return 1.0 + F32_U * (rows.shape[1] + 2) * gain * xmax + d(x.name) * gain
    ta, tb = (prog.tensors[t] for t in step.inputs)
    if step.op in ("add", "sub"):
        return 1.01 + F32_U * (_xmax(ta) + _xmax(tb)) / ys + (d(ta.name) * ta.scale + d(tb.name) * tb.scale) / ys
    if step.op == "mul":
        da, db = d(ta.name) * ta.scale, d(tb.name) * tb.scale
        return 1.0 + F32_U * 3 * _xmax(ta) * _xmax(tb) / ys + (da * _xmax(tb) + db * _xmax(ta) + da * db) / ys
    raise AssertionError(f"step {step.name} ({step.op}) writes int16 {out!r}")
