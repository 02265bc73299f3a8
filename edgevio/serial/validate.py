"""`edgevio validate`: the firmware on a board (or QEMU) over its serial port, output bytes
against the reference interpreter's.

The device runs the serial harness (firmware/boards/serial_harness.c, `make m55-serial` /
`make n6dk-serial`); the host checks that the device's model has this build's input and
output sizes, sends every test vector, and compares every output byte. Library function
`validate_build`; the CLI verb is edgevio/commands/validate.py.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import numpy as np

from edgevio.errors import UserError
from edgevio.serial.protocol import Link, SerialError, check_port, open_port
from edgevio.sim import make, qemu


def _vectors(program, build_dir: Path, inputs_path, info: dict) -> tuple[dict, dict, dict | None]:
    """The build's vectors and expected outputs (checked against the reference interpreter,
    UserError on a stale or damaged build), or inputs_path's and the reference's outputs;
    and inputs_path's float arrays where it holds them (edgevio.verify.load_inputs)."""
    from edgevio.refint.interpreter import run_program
    from edgevio.verify import load_inputs, load_stored_vectors

    stored = load_stored_vectors(build_dir, program, info)
    if inputs_path is None:
        return stored + (None,)
    inputs, given_floats = load_inputs(program, inputs_path)
    return inputs, run_program(program, inputs), given_floats


@contextlib.contextmanager
def _device(build_dir: Path, port: str | None, sim: str | None, baud: int, timeout: float):
    if sim == "qemu":
        from edgevio.serial.qemu_link import serial_harness

        from edgevio.sim.elfcheck import check_elf

        make.build(build_dir, "m55-serial")
        check_elf(build_dir / "fw_m55_serial.elf", build_dir)
        with serial_harness(build_dir / "fw_m55_serial.elf", timeout) as (ser, url):
            yield ser, f"QEMU {qemu.MACHINE} UART0 at {url}"
        return
    ser = open_port(port, baud, timeout)
    try:
        yield ser, port
    finally:
        ser.close()


def validate_build(build_dir: str | Path, port: str | None = None, sim: str | None = None,
                   inputs_path: str | Path | None = None, baud: int = 921600, timeout: float = 10.0,
                   quit_after: bool | None = None, float_model: str | Path | None = None) -> dict[str, Any]:
    """Validate over `port` (a device, pty or URL) or `sim="qemu"`. Returns the report; with
    float_model its "float" section compares the device's outputs with the float model's."""
    from edgevio.verify import load_build

    if (port is None) == (sim is None):
        raise UserError("give either --port (a board's serial port) or --sim qemu.")
    if sim not in (None, "qemu"):
        raise UserError(f"unknown simulator {sim!r} (validate supports qemu).")
    if port is not None:
        check_port(port)  # before any work: some of pyserial's URL handlers write files
    build_dir, program, build = load_build(build_dir)
    inputs, expected, given_floats = _vectors(program, build_dir, inputs_path, build)
    float_onnx = None
    if float_model is not None:
        from edgevio.accuracy import load_float_model

        float_onnx = load_float_model(float_model, program)  # before the device is opened
    n = int(next(iter(inputs.values())).shape[0])
    in_sizes = [program.tensors[k].size for k in program.inputs]
    out_sizes = [program.tensors[k].nbytes for k in program.outputs]  # an int16 output: 2 bytes a value
    ins = [np.ascontiguousarray(inputs[k], dtype=np.int8).reshape(n, -1) for k in program.inputs]
    # outputs compared byte by byte (an int16 one as its little-endian bytes)
    want = [np.ascontiguousarray(expected[k], dtype=expected[k].dtype.newbyteorder("<")).reshape(n, -1).view(np.int8)
            for k in program.outputs]
    with _device(build_dir, port, sim, baud, timeout) as (ser, name):
        link = Link(ser, name, timeout)
        info = link.info()
        if info.inputs != in_sizes or info.outputs != out_sizes:
            raise SerialError(f"{name} runs a different model: inputs {info.inputs} and outputs {info.outputs} bytes, "
                              f"this build's are {in_sizes} and {out_sizes}; flash this build's serial harness.")
        differing = compared = 0
        first_bad = None
        per_output = {k: 0 for k in program.outputs}
        ticks = []
        received = [np.zeros_like(w) for w in want]  # the device's outputs, for --float
        for v in range(n):
            got, t = link.run(b"".join(a[v].tobytes() for a in ins), sum(out_sizes))
            ticks.append(t)
            off = 0
            for k, w, r in zip(program.outputs, want, received):
                part = np.frombuffer(got[off:off + w.shape[1]], dtype=np.int8)
                if part.size == w.shape[1]:
                    r[v] = part
                d = int((part != w[v]).sum()) if part.size == w.shape[1] else w.shape[1]
                off += w.shape[1]
                per_output[k] += d
                differing += d
                compared += w.shape[1]
                if d and first_bad is None:
                    first_bad = v
        if (sim == "qemu") if quit_after is None else quit_after:
            link.quit()  # the harness returns from main (QEMU then exits); a board's keeps serving
    against = None
    if float_model is not None:
        from edgevio.accuracy import against_float

        fw = {k: r.view(expected[k].dtype.newbyteorder("<")).reshape(np.shape(expected[k]))
              for k, r in zip(program.outputs, received)}
        against = against_float(program, float_model, fw, inputs, given_floats, inputs_path, float_onnx)
    per = float(np.mean(ticks)) if ticks else 0.0
    timing: dict[str, Any] = {"ticks_per_inference": per, "tick_hz": info.tick_hz}
    if sim == "qemu":
        timing["instructions_per_inference"] = per * qemu.INSTRUCTIONS_PER_SYSTICK
    elif info.tick_hz:
        timing["seconds_per_inference"] = per / info.tick_hz
    return {"build": str(build_dir), "device": name, "target": build.get("target"), "vectors": n,
            "bytes_compared": compared, "bytes_differing": differing,
            "outputs": {k: {"bytes": int(w.size), "differing": per_output[k]} for k, w in zip(program.outputs, want)},
            "first_mismatching_vector": first_bad, "device_info": info.__dict__, "timing": timing,
            "float": against, "ok": differing == 0}
