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
    for number, line in enumerate(text.splitlines(), 1):
        try:
            _parse_line(run, line)
        except (ValueError, IndexError):  # bad hex or numbers: not what edgevio's harness prints
            raise UserError(f"firmware output line {number} ({line[:60]!r}) is malformed: the binary is not this "
                            f"build's harness or is damaged; {RECOMPILE}.") from None
    return run


def _parse_line(run: "FirmwareRun", line: str) -> None:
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


BUILD_KEYS = ("target", "rounding", "steps", "vectors")
MEMORY_KEYS = ("weights_bytes", "arena_bytes", "liveness_lower_bound", "arena_over_bound", "io_bytes", "placement")
PLACEMENT_KEYS = ("offset", "bytes", "first_step", "last_step", "tensor", "reuses")
RECOMPILE = "re-run `edgevio compile`"


BUILT_PATTERNS = ("*.c", "*.h", "Makefile", "*.bin", "*.npz", "*.elf", "fw_host*", "program/*", "kernels/*",
                  "board/**/*", ".edgevio-*")


def build_files(build_dir: str | Path) -> tuple[str, ...]:
    """The files of a build that verify, validate and flash read (the reports, vectors, sources
    make compiles and the binaries it links): an output must not replace one."""
    build_dir = Path(build_dir)
    fixed = [build_dir / f for f in ("build.json", "memory.json", "vectors.npz", "expected.npz", "vectors.bin")]
    found = [p for pat in BUILT_PATTERNS for p in build_dir.glob(pat) if p.is_file()] if build_dir.is_dir() else []
    return tuple(dict.fromkeys(str(p) for p in fixed + sorted(found)))


def _damaged(path: Path, what: str) -> UserError:
    return UserError(f"{path} {what}: the build is damaged or stale; {RECOMPILE}.")


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise _damaged(path, "does not exist")
    try:
        return fileio.json_loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _damaged(path, f"is not readable JSON ({exc.__class__.__name__})") from None


def load_build(build_dir: str | Path) -> tuple[Path, Program, dict[str, Any]]:
    """The build's report and integer program; UserError naming the file if either is damaged."""
    build_dir = Path(build_dir)
    path = build_dir / "build.json"
    if not path.is_file():
        raise UserError(f"{build_dir} is not an edgevio build directory (no build.json); run `edgevio compile` first.")
    info = _read_json(path)
    if not isinstance(info, dict) or any(k not in info for k in BUILD_KEYS):
        why = (f"lacks the keys {[k for k in BUILD_KEYS if k not in info]}" if isinstance(info, dict)
               else f"holds a JSON {type(info).__name__}, not an object")
        raise UserError(f"{path} is not an edgevio build report (it {why}): {build_dir} is not a build; {RECOMPILE}.")
    try:
        program = Program.load(build_dir / "program")
    except UserError as exc:
        msg = str(exc).rstrip(".")
        if str(build_dir / "program") not in msg:
            msg = f"{build_dir / 'program'}: {msg}"
        raise UserError(f"{msg}; the build is damaged, {RECOMPILE}.") from None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise _damaged(build_dir / "program", f"is not a valid integer program ({exc.__class__.__name__})") from None
    if info["steps"] != len(program.steps) or info["rounding"] != program.rounding:
        raise _damaged(path, f"does not describe {build_dir / 'program'} (steps {info['steps']!r} vs "
                             f"{len(program.steps)}, rounding {info['rounding']!r} vs {program.rounding!r})")
    return build_dir, program, info


def load_memory(build_dir: Path) -> dict[str, Any]:
    """BUILD/memory.json, checked for the keys the verify report and summary use."""
    path = build_dir / "memory.json"
    mem = _read_json(path)
    ok = isinstance(mem, dict) and all(k in mem for k in MEMORY_KEYS)
    ok = ok and all(isinstance(mem[k], (int, float)) and not isinstance(mem[k], bool) for k in MEMORY_KEYS[:4])
    ok = ok and isinstance(mem["io_bytes"], dict) and all(isinstance(v, int) for v in mem["io_bytes"].values())
    ok = ok and isinstance(mem["placement"], list) and all(
        isinstance(p, dict) and all(k in p for k in PLACEMENT_KEYS) for p in mem["placement"])
    if not ok:
        raise _damaged(path, f"is not an edgevio memory report (it needs the keys {list(MEMORY_KEYS)})")
    return mem


def _stored_npz(path: Path, what: str) -> dict[str, np.ndarray]:
    try:
        return fileio.read_npz(path, what)
    except UserError:
        if not path.is_file():
            raise _damaged(path, "does not exist") from None
        raise _damaged(path, "is not a readable .npz archive") from None


def _check_stored(path: Path, arrays: dict[str, np.ndarray], names: list[str], program: Program,
                  n: int | None) -> int:
    """Every tensor of `names` in its dtype (int8, or int16), samples first, with the
    program's per-sample shape."""
    from edgevio.refint.interpreter import sample_shape

    for name in names:
        if name not in arrays:
            raise _damaged(path, f"has no array {name!r} (it has {sorted(arrays)})")
        arr = arrays[name]
        want = sample_shape(program.tensors[name].shape)
        dtype = program.tensors[name].dtype
        if arr.dtype != np.dtype(dtype) or arr.ndim == 0 or tuple(arr.shape[1:]) != want:
            raise _damaged(path, f"holds {name!r} as {arr.dtype} {tuple(arr.shape)}, the program needs {dtype} "
                                 f"(N,) + {want}")
        if n is None:
            n = int(arr.shape[0])
        if arr.shape[0] != n or n == 0:
            raise _damaged(path, f"holds {arr.shape[0]} rows of {name!r}, expected {n}")
    return n if n is not None else 0


def load_stored_vectors(build_dir: Path, program: Program, info: dict[str, Any]) -> tuple[dict, dict]:
    """BUILD/vectors.npz and BUILD/expected.npz, checked against each other, BUILD/vectors.bin,
    build.json and a fresh run of the reference interpreter on BUILD/program: a stale or
    damaged build is refused here (UserError), never reported as a firmware failure."""
    from edgevio.refint.interpreter import run_program

    vpath, epath, bpath = build_dir / "vectors.npz", build_dir / "expected.npz", build_dir / "vectors.bin"
    inputs = _stored_npz(vpath, "test vectors")
    n = _check_stored(vpath, inputs, program.inputs, program, None)
    if n != info["vectors"]:
        raise _damaged(vpath, f"holds {n} vectors but {build_dir / 'build.json'} says {info['vectors']!r}")
    expected = _stored_npz(epath, "expected outputs")
    _check_stored(epath, expected, program.outputs, program, n)
    if not bpath.is_file():
        raise _damaged(bpath, "does not exist")
    if bpath.read_bytes() != vecfile.encode(program, inputs):
        raise _damaged(bpath, f"does not hold the vectors of {vpath}")
    try:
        ref = run_program(program, inputs)
    except UserError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise _damaged(build_dir / "program", f"cannot be run by the reference interpreter ({exc.__class__.__name__})") from None
    if any(not np.array_equal(ref[k], expected[k]) for k in program.outputs):
        raise UserError(f"{epath} does not match the reference interpreter on {build_dir / 'program'}: "
                        f"the build is stale or damaged; {RECOMPILE}.")
    return inputs, expected


def _check_input_arrays(program: Program, arrays: dict[str, np.ndarray], path, names: list[str], as_float: bool) -> None:
    """As quantize/infer check a calibration file (quant.calibrate.check_calibration): per-sample
    shape, numeric dtype (int8 for program inputs), finite values, one non-zero sample count."""
    from edgevio.refint.interpreter import sample_shape

    counts = {}
    for name in names:
        arr = arrays[name]
        want = sample_shape(program.tensors[program.float_inputs[name] if as_float else name].shape)
        if arr.ndim == 0 or tuple(arr.shape[1:]) != want:
            raise UserError(f"inputs array {name!r} in {path} has per-sample shape {tuple(arr.shape[1:])}, "
                            f"but the model input expects {want} (samples first).")
        if as_float and arr.dtype.kind not in "fiu":
            raise UserError(f"inputs array {name!r} in {path} has dtype {arr.dtype}; expected numbers.")
        if not as_float and arr.dtype != np.int8:
            raise UserError(f"inputs array {name!r} in {path} has dtype {arr.dtype}; expected int8 for an "
                            f"integer program input (or float values under the model input names).")
        if arr.dtype.kind == "f":
            for start in range(0, arr.shape[0], 1024):
                if not np.all(np.isfinite(arr[start:start + 1024])):
                    raise UserError(f"inputs array {name!r} in {path} contains NaN or infinite values.")
        counts[name] = int(arr.shape[0])
    if 0 in counts.values():
        empty = next(k for k, v in counts.items() if v == 0)
        raise UserError(f"inputs array {empty!r} in {path} holds no samples (0 rows).")
    if len(set(counts.values())) > 1:
        raise UserError(f"inputs arrays in {path} disagree on the number of samples: {counts}.")


def load_inputs(program: Program, path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
    """Calibration-format .npz (float, keyed by model input names) or int8 keyed by program
    inputs. Returns the int8 program inputs, and the file's float arrays under the model
    input names where it holds them as floats (what `--float` feeds the float model), else None."""
    from edgevio.refint.interpreter import check_inputs, quantize_inputs

    arrays = fileio.read_npz(path, "inputs")
    floats, ints = list(program.float_inputs), list(program.inputs)
    have_float = bool(floats) and set(floats) <= set(arrays)
    have_int = set(ints) <= set(arrays)
    all_float = have_float and all(arrays[k].dtype.kind == "f" for k in floats)
    if have_float and (not have_int or all_float):
        _check_input_arrays(program, arrays, path, floats, as_float=True)
        given = {k: arrays[k] for k in floats}
        q = quantize_inputs(program, given)
        check_inputs(program, q)
        return q, given if all_float else None
    if have_int:
        _check_input_arrays(program, arrays, path, ints, as_float=False)
        q = {k: arrays[k] for k in ints}
        check_inputs(program, q)
        return q, None
    want = floats or ints
    missing = next(k for k in want if k not in arrays)
    raise UserError(f"inputs file {path} has no array for model input {missing!r} (it has "
                    f"{sorted(arrays)}; expected the model inputs {sorted(want)}).")


def build_firmware(build_dir: Path, sim: str, sanitize: bool = False) -> Path:
    from edgevio.sim.elfcheck import check_elf

    if sim == "host":
        target = "sanitize" if sanitize else "host"
        make.build(build_dir, target)
        fw = build_dir / ("fw_host_san" if sanitize else "fw_host")
    else:
        make.build(build_dir, "m55")
        fw = build_dir / "fw_m55.elf"
    check_elf(fw, build_dir)  # a binary damaged after make built it: exit 2, not a firmware FAILED
    return fw


def run_firmware(build_dir: Path, fw: Path, sim: str, vectors_path: Path, args: list[str] = ()) -> FirmwareRun:
    argv = [str(vectors_path)] + list(args)
    try:
        if sim == "host":
            res = host.run(fw, argv, timeout=RUN_TIMEOUT_S[sim], cwd=build_dir)
        else:
            res = qemu.run(fw, argv, timeout=RUN_TIMEOUT_S[sim], cwd=build_dir)
    except OSError as exc:  # an empty or foreign file where make left it up to date
        raise UserError(f"firmware {fw} cannot be run ({exc.strerror or exc.__class__.__name__}): the build is "
                        f"damaged; delete {fw.name} and run `make -C {build_dir} firmware` again, or {RECOMPILE}.") from None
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
        # compare in elements of the tensor's dtype (int16 steps dump 2 bytes per element,
        # little endian): a byte index is not an element index, and a byte is not a value
        dtype = np.dtype(program.tensors[name].dtype).newbyteorder("<")
        want = np.ascontiguousarray(ref[name][0]).astype(dtype).ravel()
        if i not in dumps:
            return {"step": i, "name": step.name, "op": step.op, "source": step.source, "tensor": name,
                    "missing": True}
        raw = dumps[i]
        if len(raw) != want.nbytes:
            return {"step": i, "name": step.name, "op": step.op, "source": step.source, "tensor": name,
                    "size_firmware": len(raw), "size_reference": int(want.nbytes)}
        got = np.frombuffer(raw, dtype=dtype)
        if (got != want).any():
            flat = _first_difference(got, want)
            shape = program.tensors[name].shape
            return {"step": i, "name": step.name, "op": step.op, "source": step.source, "tensor": name,
                    "vector": vector, "flat_index": flat, "index": [int(v) for v in np.unravel_index(flat, shape)],
                    "firmware": int(got[flat]), "reference": int(want[flat]),
                    "differing": int((got != want).sum()), "elements": int(want.size),
                    "dtype": np.dtype(program.tensors[name].dtype).name}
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


def firmware_arrays(program: Program, run: FirmwareRun, expected: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The firmware's outputs as int8 (or int16, little endian) arrays shaped as the
    reference's (a missing or short output is left as zeros: the byte comparison has already
    counted it as differing)."""
    out = {}
    for k, name in enumerate(program.outputs):
        dtype = np.dtype(program.tensors[name].dtype).newbyteorder("<")
        arr = np.zeros(np.shape(expected[name]), dtype=dtype).reshape(n, -1)
        for v in range(n):
            raw = run.outputs.get(v, {}).get(k, b"")
            got = np.frombuffer(raw[:len(raw) // dtype.itemsize * dtype.itemsize], dtype=dtype)
            if got.size == arr.shape[1]:
                arr[v] = got
        out[name] = arr.reshape(np.shape(expected[name]))
    return out


def verify_build(build_dir: str | Path, inputs_path: str | Path | None = None, sim: str = "host",
                 sanitize: bool = False, profile: bool = False, float_model: str | Path | None = None) -> dict[str, Any]:
    """Run the firmware, compare every output byte. Returns the report (see keys below).

    Without inputs_path the expected outputs are the build's expected.npz, first checked
    against a fresh reference-interpreter run on the build's program and vectors (UserError
    if the build is stale or damaged), so the comparison is firmware vs reference. With
    float_model, the report's "float" section also compares the firmware's dequantized
    outputs with the float model's (edgevio.accuracy)."""
    if sim not in SIMS:
        raise UserError(f"unknown simulator {sim!r} (expected one of {', '.join(SIMS)}).")
    from edgevio.refint.interpreter import run_program

    build_dir, program, info = load_build(build_dir)
    mem = load_memory(build_dir)
    # the stored vectors and outputs against each other and a fresh reference run: a stale
    # or damaged build is bad input (exit 2), not a firmware failure
    inputs, expected = load_stored_vectors(build_dir, program, info)
    given_floats = None
    if inputs_path is not None:
        inputs, given_floats = load_inputs(program, inputs_path)
        expected = run_program(program, inputs)
    if float_model is not None:
        from edgevio.accuracy import load_float_model

        float_onnx = load_float_model(float_model, program)  # before the firmware runs
    fw = build_firmware(build_dir, sim, sanitize)
    with tempfile.TemporaryDirectory(prefix="edgevio-verify-") as tmp:
        if inputs_path is None:
            vectors_path = (build_dir / "vectors.bin").resolve()
        else:
            vectors_path = Path(tmp) / "vectors.bin"
            vectors_path.write_bytes(vecfile.encode(program, inputs))
        n = vecfile.count(inputs)
        run = run_firmware(build_dir, fw, sim, vectors_path, ["--profile"] if profile else [])
        compared = differing = 0
        first_bad = None
        per_output = {}
        for k, name in enumerate(program.outputs):
            # compared byte by byte: an int16 output is its little-endian bytes
            want = np.ascontiguousarray(expected[name], dtype=expected[name].dtype.newbyteorder("<")).reshape(n, -1).view(np.int8)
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
    against = None
    if float_model is not None:
        from edgevio.accuracy import against_float

        against = against_float(program, float_model, firmware_arrays(program, run, expected, n), inputs,
                                given_floats, inputs_path, float_onnx)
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
            "profile": step_profile(program, run, sim) if profile else None, "float": against,
            "ok": differing == 0}
