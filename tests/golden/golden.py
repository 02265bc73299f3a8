"""Golden firmware outputs: what each test model's host firmware prints, hashed and sampled.

For every test model (fixed seeds) the build is compiled for the host, made, and run; the
int8 (or int16) outputs of the firmware (not of the reference) are hashed per output tensor, with a
readable sample of the first vectors (first 32 values of each, space separated). tests/test_codegen_golden.py recomputes and compares
byte for byte; `python tests/golden/update.py` rewrites them and prints what changed.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from edgevio import fileio  # noqa: E402
from edgevio.codegen import testmodels  # noqa: E402

N_VECTORS = 100
SAMPLE_VECTORS = 2
HAND_BUILT = {"allops_double": ("allops", "double"), "allops_single": ("allops", "single"),
              "mlp": ("mlp", "double"), "convnet": ("convnet", "double")}


def names() -> list[str]:
    from edgevio import testmodels as torch_models

    return [f"prog_{k}" for k in HAND_BUILT] + [f"torch_{k}" for k in torch_models.NAMES]


def _build(name: str, work: Path) -> Path:
    from edgevio.commands.compile import compile_model

    out = work / name
    if name.startswith("prog_"):
        model, rounding = HAND_BUILT[name[5:]]
        prog = work / f"{name}.prog"
        prog.mkdir(parents=True, exist_ok=True)
        testmodels.MODELS[model](rounding=rounding).save(prog)
        compile_model(prog, "host", out, n_vectors=N_VECTORS, seed=0)
    else:
        from edgevio import testmodels as torch_models

        tm = name[6:]
        q = testmodels.qdq_testmodel(tm, work / "models")
        fileio.write_npz(work / f"{tm}.inputs.npz", torch_models.calibration(tm, N_VECTORS, seed=1))
        compile_model(q, "host", out, inputs=work / f"{tm}.inputs.npz")
    return out


def compute(name: str, work: Path) -> dict:
    """Compile, make and run one golden model; return its golden record."""
    from edgevio.lower.program import Program
    from edgevio.verify import build_firmware, run_firmware

    build = _build(name, work)
    program = Program.load(build / "program")
    fw = build_firmware(build, "host")
    run = run_firmware(build, fw, "host", (build / "vectors.bin").resolve())
    memory = json.loads((build / "memory.json").read_text())
    outputs = {}
    for k, tname in enumerate(program.outputs):
        data = b"".join(run.outputs[v][k] for v in sorted(run.outputs))
        dtype = np.dtype(program.tensors[tname].dtype).newbyteorder("<")  # int16 outputs: little endian
        arr = np.frombuffer(data, dtype=dtype).reshape((len(run.outputs),) + program.tensors[tname].shape[1:])
        outputs[tname] = {"shape": list(arr.shape), "sha256": hashlib.sha256(data).hexdigest(),
                          "sample": [" ".join(str(v) for v in row) for row in
                                     arr[:SAMPLE_VECTORS].reshape(SAMPLE_VECTORS, -1)[:, :32].tolist()]}
    return {"model": name, "target": "host", "rounding": program.rounding, "vectors": len(run.outputs),
            "steps": [s.op for s in program.steps], "weights_bytes": memory["weights_bytes"],
            "arena_bytes": memory["arena_bytes"], "liveness_lower_bound": memory["liveness_lower_bound"],
            "outputs": outputs}


def path(name: str) -> Path:
    return HERE / f"{name}.json"


def dumps(record: dict) -> str:
    return json.dumps(record, indent=1, sort_keys=True) + "\n"


def diff(old: dict | None, new: dict) -> list[str]:
    """Human lines saying what changed between two records."""
    if old is None:
        return ["new golden file"]
    lines = []
    for key in sorted(set(old) | set(new)):
        if key == "outputs":
            continue
        if old.get(key) != new.get(key):
            lines.append(f"{key}: {old.get(key)} -> {new.get(key)}")
    for t in sorted(set(old.get("outputs", {})) | set(new["outputs"])):
        a, b = old.get("outputs", {}).get(t), new["outputs"].get(t)
        if a is None or b is None:
            lines.append(f"output {t}: {'added' if a is None else 'removed'}")
        elif a["sha256"] != b["sha256"]:
            sa = np.array([r.split() for r in a["sample"]])
            sb = np.array([r.split() for r in b["sample"]])
            changed = int((sa != sb).sum()) if sa.shape == sb.shape else "all"
            lines.append(f"output {t}: sha256 {a['sha256'][:12]} -> {b['sha256'][:12]}, "
                         f"{changed} of {sb.size} sampled values changed")
    return lines
