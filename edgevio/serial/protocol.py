"""The framed request/reply protocol of the serial validation harness (host side).

The device side is firmware/boards/serial_harness.c; the frame, both ways:

    0xA5 0x5A | type (1 byte) | length (u32 LE) | payload | CRC-32 (u32 LE, zlib's)

with the CRC over type, length and payload. Requests 'I' (info), 'R' (run one inference on
the concatenated inputs), 'Q' (quit); replies 'i', 'r', 'q', or 'e' (an error code byte and
an ASCII reason). Every read is bounded by a deadline; a reply that is late, cut short or
fails its CRC is one clear sentence (SerialError), never a hang.
"""

from __future__ import annotations

import struct
import time
import zlib
from dataclasses import dataclass

from edgevio.errors import UserError

SYNC = b"\xa5\x5a"
INFO_MAGIC = b"EVSH1\0"
MAX_PAYLOAD = 1 << 24


class SerialError(UserError):
    """The link or the device misbehaved (exit 2: nothing was validated)."""


def encode(kind: bytes, payload: bytes = b"") -> bytes:
    body = kind + struct.pack("<I", len(payload)) + payload
    return SYNC + body + struct.pack("<I", zlib.crc32(body))


@dataclass
class DeviceInfo:
    inputs: list[int]    # bytes per input, program order
    outputs: list[int]   # bytes per output
    steps: int
    arena_bytes: int
    tick_hz: int

    @classmethod
    def decode(cls, payload: bytes) -> DeviceInfo:
        if len(payload) < 26 or payload[:6] != INFO_MAGIC:
            raise SerialError("the device's info reply is not an edgevio serial harness's (bad magic).")
        n_in, n_out, steps, arena, hz = struct.unpack_from("<5I", payload, 6)
        sizes = list(struct.unpack_from(f"<{n_in + n_out}I", payload, 26)) if len(payload) == 26 + 4 * (n_in + n_out) else None
        if sizes is None:
            raise SerialError(f"the device's info reply has {len(payload)} bytes, not the {26 + 4 * (n_in + n_out)} "
                              f"its {n_in} inputs and {n_out} outputs need.")
        return cls(sizes[:n_in], sizes[n_in:], steps, arena, hz)


def transfer_seconds(port, n_bytes: int) -> float:
    """Time the line needs for n_bytes at the port's baud rate (10 bits a byte), doubled."""
    baud = getattr(port, "baudrate", None) or 115200
    return 2.0 * 10 * n_bytes / baud


def guarded(name: str, call, *args):
    """A pyserial call whose failure (a write timeout, a vanished USB device) is one sentence."""
    import serial

    try:
        return call(*args)
    except (serial.SerialException, OSError) as exc:
        raise SerialError(f"{name}: the serial link failed ({exc}).") from None


def read_exact(name: str, port, n: int, deadline: float, late) -> bytes:
    """n bytes from port by time.monotonic() `deadline`; past it, SerialError(late(bytes got))."""
    buf = bytearray()
    while len(buf) < n:
        if time.monotonic() > deadline:
            raise SerialError(late(len(buf)))
        buf += guarded(name, port.read, n - len(buf)) or b""
    return bytes(buf)


class Link:
    """Requests and replies over an open pyserial port (any object with read/write)."""

    def __init__(self, port, name: str, timeout: float = 10.0):
        self.port, self.name, self.timeout = port, name, timeout

    def _read_exact(self, n: int, deadline: float, what: str) -> bytes:
        return read_exact(self.name, self.port, n, deadline,
                          lambda got: f"{self.name}: no complete {what} within {self.timeout:g} s "
                                      f"(got {got} of {n} bytes); is the serial harness running there?")

    def write(self, data: bytes) -> None:
        """Bounded by --timeout plus the time the bytes take on the line."""
        if hasattr(self.port, "write_timeout"):
            self.port.write_timeout = self.timeout + transfer_seconds(self.port, len(data))
        guarded(self.name, self.port.write, data)

    def read_frame(self, timeout: float | None = None, expect_bytes: int = 0) -> tuple[bytes, bytes]:
        """The next frame; the wait is the timeout plus the line time of `expect_bytes`."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout) \
            + transfer_seconds(self.port, expect_bytes)
        prev = b""
        while True:  # skip anything before the sync bytes (boot messages, line noise)
            b = self._read_exact(1, deadline, "reply")
            if prev == SYNC[:1] and b == SYNC[1:]:
                break
            prev = b
        head = self._read_exact(5, deadline, "reply header")
        kind, n = head[:1], struct.unpack("<I", head[1:])[0]
        if n > MAX_PAYLOAD:
            raise SerialError(f"{self.name}: reply announces {n} bytes, more than any model's outputs; the line is corrupt.")
        payload = self._read_exact(n, deadline, f"{n}-byte reply")
        crc = struct.unpack("<I", self._read_exact(4, deadline, "reply CRC"))[0]
        if crc != zlib.crc32(head + payload):
            raise SerialError(f"{self.name}: a reply failed its CRC check (the line is corrupt or the baud rate is wrong).")
        return kind, payload

    def request(self, kind: bytes, payload: bytes, expect: bytes, timeout: float | None = None,
                reply_bytes: int = 0) -> bytes:
        frame = encode(kind, payload)
        self.write(frame)
        # the device reads the whole request before it answers
        got, body = self.read_frame(timeout, len(frame) + reply_bytes)
        if got == b"e":
            code = body[0] if body else -1
            raise SerialError(f"{self.name}: the device refused the request (code {code}: "
                              f"{body[1:].decode('ascii', 'replace')}).")
        if got != expect:
            raise SerialError(f"{self.name}: expected a {expect!r} reply, got {got!r}.")
        return body

    def info(self) -> DeviceInfo:
        return DeviceInfo.decode(self.request(b"I", b"", b"i"))

    def run(self, inputs: bytes, n_outputs: int) -> tuple[bytes, int]:
        """One inference: (output bytes, device ticks)."""
        body = self.request(b"R", inputs, b"r", reply_bytes=8 + n_outputs)
        if len(body) != 8 + n_outputs:
            raise SerialError(f"{self.name}: the device returned {len(body) - 8} output bytes, expected {n_outputs}.")
        hi, lo = struct.unpack_from("<II", body)
        return body[8:], (hi << 32) | lo

    def quit(self) -> None:
        self.request(b"Q", b"", b"q")


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


def check_port(url: str) -> None:
    """Refuse a port that is not a device path, socket:// to a loopback host or loop://:
    pyserial's other URL handlers (spy://, hwgrep://, rfc2217://, alt://) open or log to
    files named in the URL, or reach other hosts."""
    if "://" not in url:
        return  # a device path (or a pty); opening one truncates nothing
    scheme, rest = url.split("://", 1)
    if scheme == "loop" and rest in ("", "/"):
        return
    if scheme == "socket":
        host = rest.split("/", 1)[0].split("?", 1)[0].rsplit(":", 1)[0]
        if host in LOOPBACK_HOSTS and "?" not in rest:
            return
        raise SerialError(f"serial port {url!r} is refused: socket:// must name a loopback host "
                          "(socket://127.0.0.1:PORT) with no options.")
    raise SerialError(f"serial port {url!r} is refused: name a device path (/dev/ttyACM0), "
                      "socket://127.0.0.1:PORT or loop://.")


def open_port(url: str, baud: int = 115200, timeout: float = 10.0, parity: str = "N"):
    """A pyserial port: a device path (/dev/ttyACM0), a pty, or a URL (socket://host:port,
    loop://); parity "N" (the harness, 8N1) or "E" (the STM32 bootloader, 8E1). Reads
    return within 0.5 s so every caller's deadline holds. Failure to open is one sentence.
    A caller's URL has passed check_port before any work (validate_build, flash_build;
    qemu_link's is its own loopback socket)."""
    import serial

    try:
        return serial.serial_for_url(url, baudrate=baud, parity=parity, timeout=min(timeout, 0.5),
                                     write_timeout=timeout)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise SerialError(f"cannot open serial port {url}: {exc}.") from None
