"""edgevio validate: the framed protocol over pyserial's loopback, a simulated harness device
on a pseudo-terminal (bad replies, silence, another model, a wrong byte), and the real
serial harness firmware in QEMU with UART0 on a loopback socket."""

from __future__ import annotations

import json
import os
import struct
import threading
import time

import numpy as np
import pytest
import serial
from click.testing import CliRunner

from edgevio.cli import cli as main
from helpers import allops_build
from edgevio.serial.protocol import SYNC, Link, SerialError, encode
from edgevio.serial.validate import validate_build


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    return allops_build(tmp_path_factory.mktemp("validate"), "cortex-m55", n_vectors=12)


def test_frames_round_trip_and_garbage_before_sync_is_skipped():
    port = serial.serial_for_url("loop://", timeout=0.1)
    link = Link(port, "loop", timeout=1.0)
    port.write(b"boot banner\r\n" + encode(b"r", b"\x01\x02\x03"))
    assert link.read_frame() == (b"r", b"\x01\x02\x03")
    frame = bytearray(encode(b"i", b"abc"))
    frame[8] ^= 0xFF  # a payload byte flipped on the line
    port.write(bytes(frame))
    with pytest.raises(SerialError, match="CRC"):
        link.read_frame()
    port.write(encode(b"r", b"xyz")[:9])  # cut short
    t0 = time.monotonic()
    with pytest.raises(SerialError, match="no complete"):
        link.read_frame(timeout=0.3)
    assert time.monotonic() - t0 < 2


class FakeHarness(threading.Thread):
    """The serial harness's protocol on the master side of a pty, computing with the
    reference interpreter; `fault` makes it misbehave in one way."""

    def __init__(self, program, fault: str | None = None):
        super().__init__(daemon=True)
        from edgevio.refint.interpreter import run_program

        self.run_program = run_program
        self.program, self.fault = program, fault
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        self.slave = slave
        self.stop = threading.Event()

    def _read(self, n):
        buf = b""
        while len(buf) < n and not self.stop.is_set():
            buf += os.read(self.master, n - len(buf))
        return buf

    def _send(self, kind, payload):
        os.write(self.master, encode(kind, payload))

    def run(self):
        prog = self.program
        in_sizes = [prog.tensors[k].size for k in prog.inputs]
        out_sizes = [prog.tensors[k].nbytes for k in prog.outputs]  # bytes, as the harness reports them
        try:
            while not self.stop.is_set():
                prev = b""
                while True:
                    b = self._read(1)
                    if prev == SYNC[:1] and b == SYNC[1:]:
                        break
                    prev = b
                head = self._read(5)
                kind, n = head[:1], struct.unpack("<I", head[1:])[0]
                payload = self._read(n)
                self._read(4)
                if self.fault == "silent":
                    continue
                if kind == b"I":
                    sizes = in_sizes if self.fault != "other_model" else [s + 1 for s in in_sizes]
                    self._send(b"i", b"EVSH1\0" + struct.pack(f"<5I{len(sizes) + len(out_sizes)}I", len(sizes), len(out_sizes),
                                                             len(prog.steps), 0, 1000, *sizes, *out_sizes))
                elif kind == b"R":
                    if self.fault == "bad_crc":
                        frame = bytearray(encode(b"r", bytes(8 + sum(out_sizes))))
                        frame[-1] ^= 1
                        os.write(self.master, bytes(frame))
                        continue
                    xs, off = {}, 0
                    for k, s in zip(prog.inputs, in_sizes):
                        xs[k] = np.frombuffer(payload[off:off + s], dtype=np.int8).reshape((1,) + tuple(prog.tensors[k].shape[1:]))
                        off += s
                    ys = self.run_program(prog, xs)
                    out = bytearray(b"".join(np.ascontiguousarray(ys[k]).tobytes() for k in prog.outputs))
                    if self.fault == "wrong_byte":
                        out[3] ^= 0x10
                    self._send(b"r", struct.pack("<II", 0, 1234) + bytes(out))
                elif kind == b"Q":
                    self._send(b"q", b"")
        except OSError:
            pass  # the test closed the pty

    def close(self):
        self.stop.set()
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def _fake(build, fault=None):
    from edgevio.verify import load_build

    dev = FakeHarness(load_build(build)[1], fault)
    dev.start()
    return dev


def test_validate_over_a_pty_passes_and_reports_device_ticks(build):
    dev = _fake(build)
    try:
        r = validate_build(build, port=dev.path, timeout=5)
    finally:
        dev.close()
    assert r["ok"] and r["vectors"] == 12 and r["bytes_differing"] == 0 and r["bytes_compared"] > 0
    assert r["timing"]["ticks_per_inference"] == 1234 and r["timing"]["seconds_per_inference"] == pytest.approx(1.234)


def test_a_wrong_output_byte_fails_with_exit_1(build, tmp_path):
    dev = _fake(build, "wrong_byte")
    try:
        res = CliRunner().invoke(main, ["validate", str(build), "--port", dev.path, "--timeout", "5",
                                        "--json", str(tmp_path / "r.json")])
    finally:
        dev.close()
    assert res.exit_code == 1, res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["bytes_differing"] == 12 and report["first_mismatching_vector"] == 0


@pytest.mark.parametrize("fault,message", [
    ("other_model", "runs a different model"),
    ("bad_crc", "CRC"),
    ("silent", "no complete reply within 0.5 s"),
])
def test_link_faults_are_one_sentence_and_exit_2(build, fault, message):
    dev = _fake(build, fault)
    try:
        t0 = time.monotonic()
        res = CliRunner().invoke(main, ["validate", str(build), "--port", dev.path, "--timeout", "0.5"])
    finally:
        dev.close()
    assert res.exit_code == 2, res.output
    assert message in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 10


def test_bad_usage_is_exit_2(build, tmp_path):
    for args in (["validate", str(build)],  # neither --port nor --sim
                 ["validate", str(build), "--port", str(tmp_path / "no-such-tty")],
                 ["validate", str(tmp_path), "--sim", "qemu"]):  # not a build directory
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2, (args, res.output)
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


@pytest.mark.arm
@pytest.mark.qemu
def test_serial_harness_in_qemu_matches_the_reference_byte_for_byte(build, tmp_path):
    res = CliRunner().invoke(main, ["validate", str(build), "--sim", "qemu", "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["ok"] and r["bytes_differing"] == 0 and r["vectors"] == 12
    assert r["device_info"]["steps"] > 0 and r["timing"]["instructions_per_inference"] > 1000


@pytest.mark.arm
@pytest.mark.qemu
def test_the_harness_firmware_refuses_corrupt_and_unknown_frames(build):
    """The C harness's own checks: a request whose CRC (zlib's CRC-32) is wrong, or whose
    type it does not know, gets an 'e' reply, and the harness keeps serving."""
    from edgevio.serial.qemu_link import serial_harness
    from edgevio.sim import make

    make.build(build, "m55-serial")
    with serial_harness(build / "fw_m55_serial.elf", timeout=10) as (ser, url):
        link = Link(ser, url, timeout=10)
        sizes = link.info().inputs
        frame = bytearray(encode(b"R", bytes(sum(sizes))))
        frame[-1] ^= 0x01
        link.write(bytes(frame))
        kind, body = link.read_frame()
        assert kind == b"e" and body[1:] == b"CRC mismatch"
        with pytest.raises(SerialError, match="refused the request \\(code 4: unknown request type\\)"):
            link.request(b"X", b"", b"x")
        assert link.info().inputs == sizes  # still serving
        link.quit()


def test_a_failing_port_is_one_sentence_not_a_traceback():
    class WriteTimesOut:
        baudrate = 115200
        write_timeout = 1.0

        def write(self, data):
            raise serial.SerialTimeoutException("Write timeout")

        def read(self, n):
            return b""

    class Unplugged(WriteTimesOut):
        def write(self, data):
            return len(data)

        def read(self, n):
            raise serial.SerialException("device reports readiness to read but returned no data")

    with pytest.raises(SerialError, match="the serial link failed \\(Write timeout\\)"):
        Link(WriteTimesOut(), "/dev/ttyACM0", 1.0).run(b"\0" * 1000, 10)
    with pytest.raises(SerialError, match="the serial link failed"):
        Link(Unplugged(), "/dev/ttyACM0", 1.0).info()
    port = WriteTimesOut()
    with pytest.raises(SerialError):
        Link(port, "tty", 1.0).run(b"\0" * 150_528, 10)  # 150 KB at 115200 baud: ~13 s on the line
    assert port.write_timeout > 13
