"""Fit edgevio check's Cortex-M55 cost coefficients to measured per-step instruction counts.

    python -m bench.cost_fit            # prints a [cost.cpu_ops] table for target_profiles/*.toml

Compiles the codegen bench models for the cortex-m55 target, runs each in QEMU with
`verify --profile` (per-step instruction counts, -icount), and fits per step op
instructions = a * MACs + b * output elements by least squares (a, b >= 0), with one IPC
assumed. Needs arm-none-eabi-gcc and qemu-system-arm.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np


def samples() -> list[tuple[str, int, int, float]]:
    """(op, MACs, output elements, instructions) per step of every bench model."""
    from bench.codegen_bench import _models
    from edgevio.check import step_facts
    from edgevio.commands.compile import compile_model
    from edgevio.lower.program import Program
    from edgevio.verify import verify_build

    rows = []
    with tempfile.TemporaryDirectory(prefix="edgevio-costfit-") as tmp:
        work = Path(tmp)
        for name, model in _models(work):
            build = work / ("b_" + name.split()[0])
            compile_model(model, "cortex-m55", build, n_vectors=20, seed=0)
            prog = Program.load(build / "program")
            rep = verify_build(build, sim="qemu", profile=True)
            assert rep["bytes_differing"] == 0, name
            by_name = {s.name: s for s in prog.steps}
            for entry in rep["profile"]:
                step = by_name[entry["name"]]
                facts = step_facts(prog, step)
                rows.append((step.op, facts["macs"], facts["out_elements"], float(entry["instructions"])))
    return rows


def fit(rows) -> dict[str, tuple[float, float]]:
    out = {}
    for op in sorted({r[0] for r in rows}):
        sel = [r for r in rows if r[0] == op]
        macs = np.array([r[1] for r in sel], float)
        el = np.array([r[2] for r in sel], float)
        y = np.array([r[3] for r in sel], float)
        if macs.any():
            (a, b), *_ = np.linalg.lstsq(np.stack([macs, el], 1), y, rcond=None)
            if a < 0 or b < 0:  # keep the larger term alone, non-negative
                a, b = (max(float(y @ macs / (macs @ macs)), 0.0), 0.0) if a >= 0 else (0.0, float(y @ el / (el @ el)))
        else:
            a, b = 0.0, float(y @ el / (el @ el)) if el.any() else 0.0
        out[op] = (round(float(a), 3), round(float(b), 2))
    return out


def main() -> int:
    rows = samples()
    coefs = fit(rows)
    print("[cost.cpu_ops]  # instructions = cycles_per_mac * MACs + cycles_per_element * output elements")
    for op, (a, b) in coefs.items():
        print(f"{op} = {{ cycles_per_mac = {a}, cycles_per_element = {b} }}")
    total = {}
    for op, m, e, y in rows:
        a, b = coefs[op]
        t = total.setdefault(op, [0.0, 0.0])
        t[0] += y
        t[1] += a * m + b * e
    print("# per op, fitted / measured over all steps: " + ", ".join(f"{op} {p / y:.2f}" for op, (y, p) in total.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
