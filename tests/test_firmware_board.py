"""an547 board support in QEMU: startup + semihosting argv/exit code, and a real UART byte
stream over a loopback socket read with pyserial (every wait bounded, QEMU ended by PID)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time

import pytest
import serial

from edgevio.sim import qemu
from test_firmware_arith import FW, build_m55

pytestmark = [pytest.mark.arm, pytest.mark.qemu]


def test_hello_semihosting_args_and_exit_code(tmp_path):
    elf = build_m55(tmp_path, [FW / "tests/hello.c"], "hello")
    res = qemu.run(elf, ["alpha", "b2"], timeout=30)
    assert not res.timed_out
    assert res.stdout.decode().splitlines() == ["hello from edgevio", "arg 0 hello.elf", "arg 1 alpha", "arg 2 b2"]
    assert res.returncode == 3  # main returned argc


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_uart_loopback_socket_pyserial(tmp_path):
    elf = build_m55(tmp_path, [FW / "tests/uart_echo.c"], "uart_echo")
    port = _free_port()
    argv = qemu.base_argv(elf)
    # wait=on: the guest starts only once we are connected, so no early byte is lost
    argv[1:1] = ["-chardev", f"socket,id=u0,host=127.0.0.1,port={port},server=on,wait=on", "-serial", "chardev:u0"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        ser = None
        deadline = time.monotonic() + 10
        while ser is None:
            try:
                ser = serial.serial_for_url(f"socket://127.0.0.1:{port}", timeout=5)
            except serial.SerialException:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
                time.sleep(0.05)
        with ser:
            assert ser.read_until(b"\n", 64) == b"READY\n"
            sent = bytes(range(256))
            ser.write(sent)
            got = ser.read(256)
        assert got == bytes((b + 1) % 256 for b in sent)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
