"""Run a QDQ model on a samples-first .npz with the integer reference or onnxruntime."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from edgevio import fileio
from edgevio.errors import UserError
from edgevio.refint.arith import DEFAULT_ROUNDING


def run_reference(model_path, inputs: dict[str, np.ndarray], rounding: str | None = None) -> dict[str, np.ndarray]:
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.refint.interpreter import dequantize_outputs, quantize_inputs, run_program

    prog = lower_qdq(model_path, rounding or DEFAULT_ROUNDING)
    q = run_program(prog, quantize_inputs(prog, inputs))
    return dequantize_outputs(prog, q)


def reference_predictor(model_path, rounding: str | None = None):
    """`predict(x) -> y` of a one-input QDQ model on the integer reference: float samples-first
    x in, the model's (first) float output out, as run_reference computes it. The model is
    lowered once and its Session kept, so a rollout calling it window after window does not
    redo (or re-check) that per call."""
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.refint.interpreter import Session, dequantize_outputs, quantize_inputs

    prog = lower_qdq(model_path, rounding or DEFAULT_ROUNDING)
    if len(prog.float_inputs) != 1:
        raise UserError(f"model {model_path} has {len(prog.float_inputs)} inputs; the predictor takes one-input models.")
    input_name, output_name = next(iter(prog.float_inputs)), next(iter(prog.float_outputs))
    session = Session(prog)

    def predict(x: np.ndarray) -> np.ndarray:
        return dequantize_outputs(prog, session.run(quantize_inputs(prog, {input_name: x})))[output_name]

    return predict


def run_onnxruntime(model_path, inputs: dict[str, np.ndarray], batch: int = 256) -> dict[str, np.ndarray]:
    """onnxruntime on the QDQ model (basic optimizations: QDQ semantics, no int8 kernel fusion)."""
    from edgevio.onnxutil import load_model
    from edgevio.quant.calibrate import BatchRunner

    model = load_model(model_path, "model")
    names = [o.name for o in model.graph.output]
    runner = BatchRunner(model, names, batch)
    missing = [k for k in runner.input_names if k not in inputs]
    if missing:
        raise UserError(f"inputs lack model input {missing[0]!r} (got {sorted(inputs)}).")
    parts: dict[str, list] = {k: [] for k in names}
    for out in runner.run(inputs):
        for k in names:
            # one whole sample at a time (an input without a leading batch of 1): stack
            parts[k].append(out[k][None] if runner.whole else out[k])
    return {k: np.concatenate(v) for k, v in parts.items()}


def infer(model_path: str | Path, inputs_path: str | Path, out_path: str | Path, engine: str = "ref",
          rounding: str | None = None) -> dict[str, Any]:
    fileio.check_writable(out_path)
    inputs = fileio.read_npz(inputs_path, "inputs")
    from edgevio.onnxutil import load_model
    from edgevio.quant.calibrate import check_calibration

    model = load_model(model_path, "model")
    n = check_calibration(model, inputs, str(inputs_path), what="inputs")
    t0 = time.perf_counter()
    if engine == "ref":
        outputs = run_reference(model, inputs, rounding)
    elif engine == "ort":
        outputs = run_onnxruntime(model, inputs)
    else:
        raise UserError(f"engine {engine!r} is not one of ref, ort.")
    seconds = time.perf_counter() - t0
    fileio.write_npz(out_path, outputs)
    return {"engine": engine, "samples": n, "outputs": {k: list(v.shape) for k, v in outputs.items()}, "seconds": seconds}
