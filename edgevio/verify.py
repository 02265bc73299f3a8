"""Byte-exact verification of generated firmware against the reference interpreter.

Runs a build directory's firmware (host binary, or the Cortex-M55 ELF in QEMU) on test
vectors, compares every output byte with the reference interpreter's, and on a mismatch
reruns the first failing vector in dump mode to name the first integer step whose output
differs. Library function `verify_build`; the CLI verb is edgevio/commands/verify.py.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edgevio import fileio
from edgevio.codegen import vectors as vecfile
from edgevio.errors import CheckFailed, UserError
from edgevio.lower.program import Program
from edgevio.sim import host, make, qemu

SIMS = ("host", "qemu")
RUN_TIMEOUT_S = {"host": 300.0, "qemu": 900.0}


@dataclass
class FirmwareRun:
    outputs: dict[int, dict[int, bytes]] = field(default_factory=dict)  # vector -> output index -> bytes
    steps: dict[int, dict[int, bytes]] = field(default_factory=dict)    # vector -> step -> bytes
    ticks: int = 0
    step_ticks: dict[int, int] = field(default_factory=dict)   # --profile
    tick_hz: int = 0
    inferences: int = 0
    done: int = -1


def parse_output(text: str) -> FirmwareRun:
    run = FirmwareRun()
    for line in text.splitlines():
        parts = line.split(" ")
        tag = parts[0]
        if tag in ("O", "S") and len(parts) >= 3:
            data = bytes.fromhex(parts[3]) if len(parts) > 3 else b""
            target = run.outputs if tag == "O" else run.steps
            target.setdefault(int(parts[1]), {})[int(parts[2])] = data
        elif tag == "P" and len(parts) == 4:
            run.step_ticks[int(parts[1])] = (int(parts[2]) << 32) | int(parts[3])
        elif tag == "T" and len(parts) == 5:
            run.ticks = (int(parts[1]) << 32) | int(parts[2])
            run.tick_hz, run.inferences = int(parts[3]), int(parts[4])
        elif tag == "DONE":
            run.done = int(parts[1])
        elif tag == "E":
            raise UserError(f"firmware refused its input: {line[2:]}.")
    return run


def load_build(build_dir: str | Path) -> tuple[Path, Program, dict[str, Any]]:
    build_dir = Path(build_dir)
    if not (build_dir / "build.json").is_file():
        raise UserError(f"{build_dir} is not an edgevio build directory (no build.json); run `edgevio compile` first.")
    return build_dir, Program.load(build_dir / "program"), json.loads((build_dir / "build.json").read_text())


def load_inputs(program: Program, path: str | Path) -> dict[str, np.ndarray]:
    """Calibration-format .npz (float, keyed by model input names) or int8 keyed by program inputs."""
    from edgevio.refint.interpreter import check_inputs, quantize_inputs

    arrays = fileio.read_npz(path, "inputs")
    if set(program.float_inputs) and set(program.float_inputs) <= set(arrays):
        if all(np.issubdtype(arrays[k].dtype, np.floating) for k in program.float_inputs):
            q = quantize_inputs(program, {k: arrays[k] for k in program.float_inputs})
            check_inputs(program, q)
            return q
    if set(program.inputs) <= set(arrays):
        q = {k: arrays[k] for k in program.inputs}
        check_inputs(program, q)
        return q
    want = sorted(program.float_inputs) or sorted(program.inputs)
    raise UserError(f"inputs file {path} has arrays {sorted(arrays)}, expected the model inputs {want}.")


def build_firmware(build_dir: Path, sim: str, sanitize: bool = False) -> Path:
    if sim == "host":
        target = "sanitize" if sanitize else "host"
        make.build(build_dir, target)
        return build_dir / ("fw_host_san" if sanitize else "fw_host")
    make.build(build_dir, "m55")
    return build_dir / "fw_m55.elf"


def run_firmware(build_dir: Path, fw: Path, sim: str, vectors_path: Path, args: list[str] = ()) -> FirmwareRun:
    argv = [str(vectors_path)] + list(args)
    if sim == "host":
        res = host.run(fw, argv, timeout=RUN_TIMEOUT_S[sim], cwd=build_dir)
    else:
        res = qemu.run(fw, argv, timeout=RUN_TIMEOUT_S[sim], cwd=build_dir)
    text = res.stdout.decode(errors="replace")
    if res.timed_out:
        raise CheckFailed(f"firmware {fw.name} did not finish within {RUN_TIMEOUT_S[sim]:.0f} s under --sim {sim}.")
    run = parse_output(text)
    if res.returncode != 0 or run.done < 0:
        err = res.stderr.decode(errors="replace").strip().splitlines()
        raise CheckFailed(f"firmware {fw.name} exited with status {res.returncode} under --sim {sim}"
                          + (f": {err[0]}" if err else "") + ".")
    return run


def _first_difference(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.flatnonzero(a != b)[0])


def localize(program: Program, build_dir: Path, fw: Path, sim: str, vectors_path: Path,
             inputs: dict[str, np.ndarray], vector: int) -> dict[str, Any] | None:
    """Rerun one vector in dump mode; return the first step whose output differs."""
    from edgevio.refint.interpreter import run_program

    run = run_firmware(build_dir, fw, sim, vectors_path, ["--dump", "--first", str(vector), "--count", "1"])
    ref = run_program(program, {k: v[vector:vector + 1] for k, v in inputs.items()}, keep_all=True)
    dumps = run.steps.get(vector, {})
    for i, step in enumerate(program.steps):
        name = step.outputs[0]
        want = np.ascontiguousarray(ref[name][0]).view(np.int8).ravel()
        if i not in dumps:
            return {"step": i, "name": step.name, "op": step.op, "source": step.source, "tensor": name,
                    "missing": True}
        got = np.frombuffer(dumps[i], dtype=np.int8)
        if got.size != want.size or (got != want).any():
            if got.size != want.size:
                return {"step": i, "name": step.name, "op": step.op, "source": step.source, "tensor": name,
                        "size_firmware": int(got.size), "size_reference": int(want.size)}
            flat = _first_difference(got, want)
            shape = program.tensors[name].shape
            return {"step": i, "name": step.name, "op": step.op, "source": step.source, "tensor": name,
                    "vector": vector, "flat_index": flat, "index": [int(v) for v in np.unravel_index(flat, shape)],
                    "firmware": int(got[flat]), "reference": int(want[flat]),
                    "differing": int((got != want).sum()), "bytes": int(want.size)}
    return None


def step_profile(program: Program, run: FirmwareRun, sim: str) -> list[dict[str, Any]]:
    """Per-step cost per inference: QEMU instructions, or host seconds (includes the hook's
    two tick reads; the whole-inference figure in timing does not)."""
    rows = []
    n = max(run.inferences, 1)
    for i, step in enumerate(program.steps):
        t = run.step_ticks.get(i, 0) / n
        row: dict[str, Any] = {"step": i, "name": step.name, "op": step.op}
        if sim == "qemu":
            row["instructions"] = t * qemu.INSTRUCTIONS_PER_SYSTICK
        else:
            row["seconds"] = t / run.tick_hz if run.tick_hz else 0.0
        rows.append(row)
    return rows


def verify_build(build_dir: str | Path, inputs_path: str | Path | None = None, sim: str = "host",
                 sanitize: bool = False, profile: bool = False) -> dict[str, Any]:
    """Run the firmware, compare every output byte. Returns the report (see keys below)."""
    if sim not in SIMS:
        raise UserError(f"unknown simulator {sim!r} (expected one of {', '.join(SIMS)}).")
    from edgevio.refint.interpreter import run_program

    build_dir, program, info = load_build(build_dir)
    fw = build_firmware(build_dir, sim, sanitize)
    with tempfile.TemporaryDirectory(prefix="edgevio-verify-") as tmp:
        if inputs_path is None:
            inputs = fileio.read_npz(build_dir / "vectors.npz", "test vectors")
            expected = fileio.read_npz(build_dir / "expected.npz", "expected outputs")
            vectors_path = (build_dir / "vectors.bin").resolve()
        else:
            inputs = load_inputs(program, inputs_path)
            expected = run_program(program, inputs)
            vectors_path = Path(tmp) / "vectors.bin"
            vectors_path.write_bytes(vecfile.encode(program, inputs))
        n = vecfile.count(inputs)
        run = run_firmware(build_dir, fw, sim, vectors_path, ["--profile"] if profile else [])
        compared = differing = 0
        first_bad = None
        per_output = {}
        for k, name in enumerate(program.outputs):
            want = np.ascontiguousarray(expected[name]).reshape(n, -1)
            bad_here = 0
            for v in range(n):
                got = np.frombuffer(run.outputs.get(v, {}).get(k, b""), dtype=np.int8)
                if got.size != want.shape[1]:
                    d = want.shape[1]
                else:
                    d = int((got != want[v]).sum())
                compared += want.shape[1]
                bad_here += d
                if d and (first_bad is None or v < first_bad):
                    first_bad = v
            per_output[name] = {"bytes": int(want.size), "differing": bad_here}
            differing += bad_here
        where = localize(program, build_dir, fw, sim, vectors_path, inputs, first_bad) if first_bad is not None else None
    mem = json.loads((build_dir / "memory.json").read_text())
    timing: dict[str, Any] = {"inferences": run.inferences}
    if run.inferences and run.tick_hz:
        per = run.ticks / run.inferences
        timing["ticks_per_inference"] = per
        if sim == "qemu":
            timing["instructions_per_inference"] = per * qemu.INSTRUCTIONS_PER_SYSTICK
        else:
            timing["seconds_per_inference"] = per / run.tick_hz
    return {"build": str(build_dir), "sim": sim, "target": info.get("target"), "vectors": n,
            "bytes_compared": compared, "bytes_differing": differing, "outputs": per_output,
            "first_mismatch": where, "first_mismatching_vector": first_bad, "timing": timing, "memory": mem,
            "profile": step_profile(program, run, sim) if profile else None, "ok": differing == 0}
