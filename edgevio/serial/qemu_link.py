"""The serial harness in QEMU mps3-an547 with UART0 on a loopback TCP socket, reached with
pyserial's socket:// transport: the same bytes a board's UART would carry."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Iterator

from edgevio.serial.protocol import SerialError, open_port
from edgevio.sim import qemu

CONNECT_TIMEOUT_S = 10.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serial_harness(elf: str | Path, timeout: float = 10.0) -> Iterator[tuple[object, str]]:
    """(open port, its URL) of the ELF's UART0; QEMU is ended (its process group killed)
    on the way out if it has not exited by itself."""
    if shutil.which(qemu.QEMU) is None:
        raise SerialError(f"{qemu.QEMU} is not installed (apt-get install qemu-system-arm): needed for --sim qemu.")
    port = _free_port()
    argv = qemu.base_argv(Path(elf).resolve())
    # wait=on: the guest starts only once the host is connected, so no byte is lost
    argv[1:1] = ["-chardev", f"socket,id=u0,host=127.0.0.1,port={port},server=on,wait=on", "-serial", "chardev:u0"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    url = f"socket://127.0.0.1:{port}"
    ser = None
    try:
        deadline = time.monotonic() + CONNECT_TIMEOUT_S
        while ser is None:
            try:
                ser = open_port(url, timeout=timeout)
            except SerialError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    err = proc.stderr.read().decode(errors="replace").strip() if proc.poll() is not None else ""
                    raise SerialError(f"QEMU's UART socket {url} did not open within {CONNECT_TIMEOUT_S:g} s"
                                      + (f" ({err.splitlines()[0]})" if err else "") + ".") from None
                time.sleep(0.05)
        yield ser, url
    finally:
        if ser is not None:
            ser.close()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
        for stream in (proc.stdout, proc.stderr):
            stream.close()
