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


def isolated_step_agreement(qpath, prog: Program, data, rounding: str | None = None) -> dict[str, tuple[int, float]]:
    """Per step, (max LSB difference, share identical) with onnxruntime on its own inputs."""
    from edgevio.refint.ortcheck import isolated_steps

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
