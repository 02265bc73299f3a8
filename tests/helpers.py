"""Test helpers: quantize the test models once per session, run onnxruntime per sample, run
the CLI and check its one-sentence errors."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort

from edgevio.lower.program import Program


def run_cli(*args) -> tuple[int, str]:
    """edgevio with these arguments (stringified): its exit code and output."""
    from click.testing import CliRunner

    from edgevio.cli import cli

    res = CliRunner().invoke(cli, [str(a) for a in args])
    return res.exit_code, res.output


def one_sentence(out: str) -> str:
    """The one `error: ...` line a bad-input run prints (asserted: no traceback, no other line)."""
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in out, out
    return lines[0]


def ort_session(model):
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    so.log_severity_level = 3
    data = model.SerializeToString() if isinstance(model, onnx.ModelProto) else open(model, "rb").read()
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])


def ort_run(model, inputs: dict[str, np.ndarray], outputs: list[str] | None = None) -> dict[str, np.ndarray]:
    """Per-sample onnxruntime run (models are exported with batch 1)."""
    sess = ort_session(model)
    names = outputs or [o.name for o in sess.get_outputs()]
    n = len(next(iter(inputs.values())))
    rows = [sess.run(names, {k: v[i:i + 1] for k, v in inputs.items()}) for i in range(n)]
    return {k: np.concatenate([r[j] for r in rows]) for j, k in enumerate(names)}


def requantize_float(prog: Program, tensor: str, values: np.ndarray) -> np.ndarray:
    """Float values already on the tensor's grid -> its int8 (or int16) codes."""
    t = prog.tensors[tensor]
    lo, hi = (-32768, 32767) if t.dtype == "int16" else (-128, 127)
    return np.clip(np.rint(values / np.float32(t.scale)) + t.zero_point, lo, hi).astype(np.int32)


def agreement(a: np.ndarray, b: np.ndarray) -> tuple[int, float]:
    d = np.abs(a.astype(np.int32) - b.astype(np.int32))
    return int(d.max()), float((d == 0).mean())


def isolated_steps(qpath, prog: Program, data, rounding: str | None = None):
    """Feed each step onnxruntime's own int8 (int16) inputs: the kernel-level cross-check.
    Returns {step name: (the step, onnxruntime's tensors, the reference's output)}."""
    from edgevio.refint.interpreter import _compiled, _const_env, _execute

    model = onnx.load(str(qpath))
    names = [t for t, v in prog.tensors.items() if v.kind != "const"]
    have = {o.name for o in model.graph.output}
    elem = {"int8": onnx.TensorProto.INT8, "int16": onnx.TensorProto.INT16}
    model.graph.output.extend(onnx.helper.make_tensor_value_info(t, elem[prog.tensors[t].dtype], None)
                              for t in names if t not in have)
    got = ort_run(model, data, names)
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


def isolated_step_agreement(qpath, prog: Program, data, rounding: str | None = None) -> dict[str, tuple[int, float]]:
    """Per step, (max LSB difference, share identical) with onnxruntime on its own inputs."""
    return {name: agreement(ref, got[step.outputs[0]])
            for name, (step, got, ref) in isolated_steps(qpath, prog, data, rounding).items()}


def allops_build(root, target: str, n_vectors: int):
    """A build directory of the hand-built all-ops program for `target`, under root."""
    from edgevio.codegen import testmodels
    from edgevio.commands.compile import compile_model

    (root / "prog").mkdir()
    testmodels.allops().save(root / "prog")
    compile_model(root / "prog", target, root / "b", n_vectors=n_vectors)
    return root / "b"


def _real_multipliers(m, s) -> np.ndarray:
    return np.asarray(m, dtype=np.float64) * np.exp2(np.asarray(s, dtype=np.float64) - 31)


F32_U = 2.0 ** -24  # float32's unit roundoff: onnxruntime runs a QDQ step's op on float32 values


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
