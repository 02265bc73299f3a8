"""The pre-filter: what `check` says of a configuration before any training.

The untrained model (random weights, seeded) is built with the sampled kwargs, exported,
quantized on a small calibration set of standard-normal windows (the inputs are standard-
scaled; placement, memory and the cost estimate depend on the graph, not on the ranges)
and checked on the target. The result gives Optuna's constraints (each <= 0 when met):
memory (bytes over the fullest region), CPU steps (unless the space allows them), latency
over the space's budget.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from edgevio import fileio

# The search's models keep int8 graph outputs (quantize --output-bits 8), in the pre-filter
# and in the score alike: quantize's int16 default puts the output step on the Cortex-M55
# (the Neural-ART takes int8 activations only), which would make every configuration of an
# all-NPU space infeasible for a choice the search does not make.
OUTPUT_BITS = 8


def prefilter(model: str, kwargs: dict[str, Any], target: str, workdir: Path, allow_cpu_steps: bool,
              latency_budget_us: float | None, calibration_windows: int = 16, seed: int = 0) -> dict[str, Any]:
    """Check report summary of `model` built with `kwargs`, and the constraint values."""
    from edgevio import zoo
    from edgevio.commands.check import check_model
    from edgevio.export import LoadedModel, to_onnx
    from edgevio.quant.quantize import quantize

    t0 = time.perf_counter()
    workdir.mkdir(parents=True, exist_ok=True)
    net = zoo.get(model, init_seed=seed, **kwargs)
    net.eval()
    data, _ = to_onnx(LoadedModel(net, model, dict(kwargs), "search"))
    fileio.write_bytes(workdir / "untrained.onnx", data)
    rng = np.random.default_rng(seed)
    fileio.write_npz(workdir / "untrained_calib.npz", {name: rng.standard_normal((calibration_windows, *shape[1:]))
                                                       .astype(np.float32) for name, shape in net.input_spec})
    # only the int8 graph's operators and memory are judged here: plain ranges, no bias correction's passes
    quantize(workdir / "untrained.onnx", workdir / "untrained_calib.npz", workdir / "untrained.q.onnx", sqnr=False,
             bias_correction="off", output_bits=OUTPUT_BITS)
    report = check_model(str(workdir / "untrained.q.onnx"), target)
    s, m = report["summary"], report["memory"]
    overs = [r["bytes"] - r["capacity"] for r in m["regions"].values() if r["capacity"]]  # 0 = unbounded
    over = max(overs) if overs else 0
    constraints = {"memory_bytes_over": float(over),
                   "cpu_steps": 0.0 if allow_cpu_steps else float(s["cpu_steps"] if s["npu_target"] else 0)}
    latency = s["estimated_us"]
    if latency_budget_us is not None and latency is not None:
        constraints["latency_us_over"] = float(latency - latency_budget_us)
    reasons = []
    if over > 0:
        reasons.append(f"memory: {over:,} B over a region's capacity")
    if constraints["cpu_steps"] > 0:
        reasons.append(f"{s['cpu_steps']} of {s['steps']} steps on the CPU")
    if constraints.get("latency_us_over", 0.0) > 0:
        reasons.append(f"latency {latency:.0f} us over the {latency_budget_us:.0f} us budget")
    return {"feasible": not reasons, "reasons": reasons, "constraints": constraints,
            "latency_us": latency, "weights_bytes": int(m["weights_bytes"]), "arena_bytes": int(m["arena_bytes"]),
            "macs": int(s["macs"]), "steps": int(s["steps"]), "cpu_steps": int(s["cpu_steps"]),
            "seconds": round(time.perf_counter() - t0, 3)}
