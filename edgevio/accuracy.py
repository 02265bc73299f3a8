"""The deployed int8 model against the float one: `verify --float` and `validate --float`.

The firmware's int8 outputs, dequantized with the program's output scales, are compared
with onnxruntime's outputs of the float model on the same inputs, per output, with the
five figures ST Edge AI Core's `validate` reports: RMSE, MAE, max error, cosine similarity
and L2 relative error (||firmware - float|| / ||float||), each over all samples and
elements of that output. The float model sees the caller's float inputs where the
--inputs file holds them, else the build's int8 vectors dequantized (what the firmware saw).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from edgevio.errors import UserError
from edgevio.lower.program import Program

METRICS = ("rmse", "mae", "max_error", "cosine", "l2r")


def compare(reference: np.ndarray, predicted: np.ndarray) -> dict[str, float | None]:
    """The five figures of `predicted` against `reference` (the float model's output), in
    float64. cosine is 1 where both are all zero; l2r is null where the reference is."""
    r = np.asarray(reference, dtype=np.float64).ravel()
    p = np.asarray(predicted, dtype=np.float64).ravel()
    if r.shape != p.shape:
        raise ValueError(f"shapes differ: {r.shape} vs {p.shape}")
    d = p - r
    nr, npred = float(np.linalg.norm(r)), float(np.linalg.norm(p))
    if nr == 0 and npred == 0:
        cosine = 1.0
    elif nr == 0 or npred == 0:
        cosine = 0.0
    else:
        cosine = float(np.dot(r, p) / (nr * npred))
    return {"rmse": float(np.sqrt(np.mean(d * d))) if d.size else 0.0,
            "mae": float(np.mean(np.abs(d))) if d.size else 0.0,
            "max_error": float(np.max(np.abs(d))) if d.size else 0.0,
            "cosine": cosine,
            "l2r": float(np.linalg.norm(d) / nr) if nr > 0 else None}


def float_inputs_for(program: Program, int8_inputs: dict[str, np.ndarray],
                     given_floats: dict[str, np.ndarray] | None = None,
                     inputs_path: str | Path | None = None) -> tuple[dict[str, np.ndarray], str]:
    """What the float model is fed, and a phrase saying where it came from: the --inputs
    file's float arrays under the model's input names (`given_floats`, as
    edgevio.verify.load_inputs returned them), else the int8 vectors dequantized."""
    if given_floats is not None:
        return ({k: np.asarray(given_floats[k], dtype=np.float32) for k in program.float_inputs},
                f"float inputs of {inputs_path}")
    out = {}
    for fname, qname in program.float_inputs.items():
        t = program.tensors[qname]
        out[fname] = ((int8_inputs[qname].astype(np.float32) - t.zero_point) * np.float32(t.scale)).astype(np.float32)
    return out, "the int8 test vectors, dequantized"


def load_float_model(path: str | Path, program: Program):
    """The --float model, checked before any work: it must be the one the build was quantized
    from (its inputs and outputs under the build's float names, and no QuantizeLinear: a QDQ
    model would be compared with itself)."""
    from edgevio.onnxutil import graph_inputs, load_model

    model = load_model(path, "--float model")

    if any(n.op_type in ("QuantizeLinear", "DequantizeLinear") for n in model.graph.node):
        raise UserError(f"--float model {path} is a quantized (QDQ) model: give the float model it was quantized from.")
    from edgevio.quant.calibrate import sample_shape
    from edgevio.refint.interpreter import sample_shape as program_sample_shape

    shapes = {vi.name: sample_shape(vi) for vi in graph_inputs(model)}
    ins = set(shapes)
    outs = {o.name for o in model.graph.output}
    for what, want, have in (("input", program.float_inputs, ins), ("output", program.float_outputs, outs)):
        missing = [k for k in want if k not in have]
        if missing:
            raise UserError(f"--float model {path} has no {what} {missing[0]!r} (it has {sorted(have)}); give the "
                            f"float model this build was quantized from.")
    for fname, qname in program.float_inputs.items():
        want = program_sample_shape(program.tensors[qname].shape)
        if shapes[fname] != want:
            raise UserError(f"--float model {path} takes input {fname!r} per sample as {shapes[fname]}, this build "
                            f"as {want}; give the float model this build was quantized from.")
    return model


def against_float(program: Program, float_model: str | Path, firmware_int8: dict[str, np.ndarray],
                  int8_inputs: dict[str, np.ndarray], given_floats: dict[str, np.ndarray] | None = None,
                  inputs_path: str | Path | None = None, model=None) -> dict[str, Any]:
    """The report section: per float output name, the five figures of the firmware's
    dequantized outputs against the float model's (`model`: load_float_model's, if loaded;
    `given_floats` and `inputs_path` as float_inputs_for takes them)."""
    from edgevio.infer import run_onnxruntime
    from edgevio.refint.interpreter import dequantize_outputs

    if model is None:
        model = load_float_model(float_model, program)
    feed, source = float_inputs_for(program, int8_inputs, given_floats, inputs_path)
    want = run_onnxruntime(model, feed)
    got = dequantize_outputs(program, firmware_int8)
    outputs = {}
    for fname in program.float_outputs:
        ref = np.asarray(want[fname])
        pred = got[fname].reshape(ref.shape) if got[fname].size == ref.size else got[fname]
        if pred.shape != ref.shape:
            raise UserError(f"--float model {float_model} gives output {fname!r} as {tuple(ref.shape)}, the firmware "
                            f"as {tuple(pred.shape)}: give the float model this build was quantized from.")
        outputs[fname] = compare(ref, pred)
    return {"model": str(float_model), "inputs": source, "samples": int(next(iter(feed.values())).shape[0]),
            "outputs": outputs}


def summary_lines(section: dict[str, Any]) -> list[str]:
    """The human lines verify and validate print."""
    lines = [f"against the float model {section['model']} on {section['samples']} samples ({section['inputs']}):"]
    for name, m in section["outputs"].items():
        l2r = "-" if m["l2r"] is None else f"{m['l2r']:.4g}"
        lines.append(f"  {name}: rmse {m['rmse']:.4g}  mae {m['mae']:.4g}  max {m['max_error']:.4g}  "
                     f"cos {m['cosine']:.6f}  l2r {l2r}")
    return lines
