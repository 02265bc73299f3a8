"""How the reference interpreter's outputs agree with onnxruntime's on the same QDQ model:
every edgevio test model, --output-bits 8 and 16, single and double rounding.

    python -m bench.ort_agreement

int8 outputs: max |difference| and the share identical. int16 outputs: the same, and
whether every sample is within edgevio.refint.ortcheck.int16_output_tolerance (1 LSB plus
onnxruntime's float32 error plus what the producing step's int8 inputs, as far as they
differ, move the output by). Not a bench.run section (a few seconds; docs/architecture.md).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from bench.table import Table
from edgevio import fileio, testmodels
from edgevio.lower.from_qdq import lower_qdq
from edgevio.quant.quantize import quantize
from edgevio.refint.interpreter import quantize_inputs, run_program
from edgevio.refint.ortcheck import differences, int16_output_tolerance, isolated_steps

HELD_OUT = 120


def run() -> list[Table]:
    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name in testmodels.NAMES:
            testmodels.export(name, root / f"{name}.onnx")
            fileio.write_npz(root / f"{name}.npz", testmodels.calibration(name, 128))
            held = testmodels.calibration(name, HELD_OUT, seed=99)
            for bits in (8, 16):
                q = root / f"{name}.{bits}.q.onnx"
                quantize(root / f"{name}.onnx", root / f"{name}.npz", q, output_bits=bits, sqnr=False)
                for rounding in ("single", "double"):
                    prog = lower_qdq(q, rounding)
                    got = next(iter(isolated_steps(q, prog, held).values()))[1]
                    ref = run_program(prog, quantize_inputs(prog, held), keep_all=True)
                    diffs = differences(prog, got, ref)
                    for out in prog.outputs:
                        d = diffs[out]
                        wide = prog.tensors[out].dtype == "int16"
                        within = (d <= int16_output_tolerance(prog, out, diffs)).all() if wide else d.max() <= 1
                        steps8 = [t for t in diffs if prog.tensors[t].dtype == "int8" and prog.tensors[t].kind != "input"]
                        rows.append([name, bits, rounding, prog.tensors[out].dtype, int(d.max()),
                                     f"{(ref[out].ravel() == got[out].ravel()).mean():.2%}", "yes" if within else "NO",
                                     max(int(diffs[t].max()) for t in steps8) if steps8 else 0])
    return [Table(f"reference vs onnxruntime, {HELD_OUT} held-out samples per model",
                  ["model", "output bits", "rounding", "output", "max LSB", "elements identical",
                   "int8: within 1 LSB; int16: within the tolerance", "max LSB of inner int8 tensors"], rows,
                  ["inner int8 tensors: every int8 step output of the program, end to end."])]


if __name__ == "__main__":
    for t in run():
        print(t.markdown())
