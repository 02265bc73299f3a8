"""Cortex-M55 kernel speed: instructions per MAC of one-layer models under QEMU -icount.

Shapes (the issue's S1-S4), each a one-layer torch model exported, quantized (edgevio
quantize, minmax, fixed seeds), compiled for cortex-m55 and run by `edgevio verify --sim
qemu --profile`; the layer's step instructions (requantization included) over its MACs:

    S1  Linear(128, 256) on (1, 128)
    S2  Conv1d(32, 96, 1) on (1, 32, 50)
    S3  Conv2d(16, 32, 3, padding=1) on (1, 16, 16, 16)
    S4  Conv1d(32, 32, 5, padding=2, groups=32) on (1, 32, 50)

plus the zoo model seed000_csa's instructions per inference. `measure(name)` returns one
shape's figures as a dict, reusable by other benches; `run()` is bench.run's `m55` section.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from bench.table import Table

SHAPES = {
    # name: (description, torch layer factory args, input shape)
    "S1": ("fc 128 -> 256", ("linear", 128, 256), (128,)),
    "S2": ("1x1 conv T=50 32 -> 96", ("conv1d", 32, 96, 1, 0, 1), (32, 50)),
    "S3": ("3x3 conv 16x16 16 -> 32 pad 1", ("conv2d", 16, 32, 3, 1, 1), (16, 16, 16)),
    "S4": ("depthwise k=5 T=50 C=32", ("conv1d", 32, 32, 5, 2, 32), (32, 50)),
}
N_VECTORS = 4


def _layer(spec):
    from torch import nn

    kind = spec[0]
    if kind == "linear":
        return nn.Linear(spec[1], spec[2])
    c_in, c_out, k, pad, groups = spec[1:]
    cls = nn.Conv1d if kind == "conv1d" else nn.Conv2d
    return cls(c_in, c_out, k, padding=pad, groups=groups)


def macs(spec, in_shape) -> int:
    if spec[0] == "linear":
        return spec[1] * spec[2]
    c_in, c_out, k, pad, groups = spec[1:]
    spatial = [d + 2 * pad - k + 1 for d in in_shape[1:]]
    return int(np.prod(spatial)) * c_out * (c_in // groups) * k ** len(spatial)


def quantized_model(name: str, work: Path) -> Path:
    """Shape `name`'s layer (fixed seed) exported, calibrated on 32 standard normal inputs and
    quantized with edgevio quantize (minmax, int8 output); returns the .q.onnx path (the cmsis bench uses it too)."""
    import torch

    from edgevio import fileio
    from edgevio.quant.quantize import quantize

    _, spec, in_shape = SHAPES[name]
    torch.manual_seed(10)
    model = _layer(spec).eval()
    fp, calib, q = work / f"{name}.onnx", work / f"{name}.calib.npz", work / f"{name}.q.onnx"
    torch.onnx.export(model, (torch.zeros((1,) + in_shape),), str(fp), input_names=["x"], output_names=["y"],
                      opset_version=17, dynamo=False)
    rng = np.random.default_rng(0)
    fileio.write_npz(calib, {"x": rng.standard_normal((32,) + in_shape).astype(np.float32)})
    quantize(fp, calib, q, method="minmax", sqnr=False, output_bits=8)  # the int8 layer kernels are measured
    return q


def _run(model: Path, build: Path) -> dict:
    from edgevio.commands.compile import compile_model
    from edgevio.verify import verify_build

    compile_model(model, "cortex-m55", build, n_vectors=N_VECTORS, seed=0)
    rep = verify_build(build, sim="qemu", profile=True)
    if rep["bytes_differing"]:
        raise AssertionError(f"{model.name}: {rep['bytes_differing']} bytes differ in QEMU")
    return rep


def have_tools() -> bool:
    return bool(shutil.which("qemu-system-arm") and shutil.which("arm-none-eabi-gcc"))


def measure(name: str, work: str | Path | None = None) -> dict:
    """One shape's M55 figures: instructions of its conv/fc step per inference and per MAC."""
    desc, spec, in_shape = SHAPES[name]
    with tempfile.TemporaryDirectory(prefix="edgevio-m55-") as tmp:
        w = Path(work) if work else Path(tmp)
        w.mkdir(parents=True, exist_ok=True)
        rep = _run(quantized_model(name, w), w / f"b_{name}")
    layer = [r for r in rep["profile"] if r["op"] in ("conv", "fc")]
    insns = sum(r["instructions"] for r in layer)
    n = macs(spec, in_shape)
    return {"shape": name, "what": desc, "macs": n, "instructions": insns, "instructions_per_mac": insns / n,
            "instructions_per_inference": rep["timing"]["instructions_per_inference"]}


def measure_zoo(name: str = "seed000_csa", work: str | Path | None = None) -> dict:
    from edgevio.codegen import testmodels

    with tempfile.TemporaryDirectory(prefix="edgevio-m55-") as tmp:
        w = Path(work) if work else Path(tmp)
        rep = _run(testmodels.qdq_zoo_model(name, w / "models", output_bits=8), w / f"b_{name}")
    by_op: dict[str, float] = {}
    for r in rep["profile"]:
        by_op[r["op"]] = by_op.get(r["op"], 0.0) + r["instructions"]
    return {"model": name, "instructions_per_inference": rep["timing"]["instructions_per_inference"],
            "by_op": by_op}


def run() -> list[Table]:
    if not have_tools():
        return ["### Cortex-M55 kernels\n\nskipped: qemu-system-arm or arm-none-eabi-gcc not found.\n"]
    rows = []
    for name in SHAPES:
        m = measure(name)
        rows.append([name, m["what"], m["macs"], int(round(m["instructions"])), round(m["instructions_per_mac"], 3)])
    z = measure_zoo()
    top = sorted(z["by_op"].items(), key=lambda kv: -kv[1])[:6]
    notes = ["one-layer models, edgevio compile --target cortex-m55, verify --sim qemu --profile "
             "(-icount shift=0, SysTick ticks x 31.25, requantization included), 0 bytes differing.",
             f"seed000_csa: {int(round(z['instructions_per_inference'])):,} M55 instructions per inference; by op: "
             + ", ".join(f"{op} {int(round(v)):,}" for op, v in top)]
    return [Table("Cortex-M55 kernels: instructions per MAC", ["shape", "layer", "MACs", "instructions",
                                                               "instructions/MAC"], rows, notes)]


if __name__ == "__main__":
    for t in run():
        print(t.markdown() if isinstance(t, Table) else t)
