"""Host side of the STM32 system-memory bootloader's USART protocol (ST AN3155).

Checked against AN3155 as stm32flash implements it: the host sends 0x7F to autobaud and
the device ACKs 0x79 (NACK 0x1F); a command is its byte and its complement; an address is
4 bytes big-endian plus their XOR; Write Memory sends N-1, N data bytes (N <= 256, a
multiple of 4: padded with 0xFF) and the XOR of all of them; Read Memory sends N-1 and its
complement; Extended Erase sends a 16-bit page count minus one and 16-bit page numbers
(big-endian) plus the XOR, or 0xFFFF 0x00 for a mass erase; Go jumps to a vector table.
The line is 8 data bits, even parity, 1 stop bit. Every wait is bounded.
"""

from __future__ import annotations

import time
from functools import reduce

from edgevio.serial import protocol
from edgevio.serial.protocol import SerialError

ACK, NACK = 0x79, 0x1F
SYNC = 0x7F
CMD_GET, CMD_GET_ID, CMD_READ, CMD_GO, CMD_WRITE, CMD_ERASE, CMD_EXT_ERASE = 0x00, 0x02, 0x11, 0x21, 0x31, 0x43, 0x44
BLOCK = 256


def _xor(data: bytes) -> int:
    return reduce(lambda a, b: a ^ b, data, 0)


def _address(addr: int) -> bytes:
    a = addr.to_bytes(4, "big")
    return a + bytes([_xor(a)])


class Bootloader:
    def __init__(self, port, name: str, timeout: float = 5.0):
        self.port, self.name, self.timeout = port, name, timeout
        self.commands: list[int] = []
        self.version = 0

    def _read(self, n: int, what: str, timeout: float | None = None) -> bytes:
        wait = self.timeout if timeout is None else timeout
        return protocol.read_exact(self.name, self.port, n, time.monotonic() + wait,
                                   lambda got: f"{self.name}: the bootloader sent no {what} within {wait:g} s "
                                               "(is the board in bootloader mode?).")

    def _write(self, data: bytes) -> None:
        protocol.guarded(self.name, self.port.write, data)

    def _ack(self, what: str, timeout: float | None = None) -> None:
        b = self._read(1, f"answer to {what}", timeout)[0]
        if b == NACK:
            raise SerialError(f"{self.name}: the bootloader refused {what} (NACK).")
        if b != ACK:
            raise SerialError(f"{self.name}: the bootloader answered {what} with 0x{b:02x}, not ACK.")

    def _command(self, cmd: int, what: str) -> None:
        if self.commands and cmd not in self.commands:
            raise SerialError(f"{self.name}: the bootloader does not offer {what} (command 0x{cmd:02x}).")
        self._write(bytes([cmd, cmd ^ 0xFF]))
        self._ack(what)

    def sync(self, attempts: int = 3) -> None:
        """Autobaud: 0x7F until ACK (or NACK: already synchronized)."""
        for _ in range(attempts):
            protocol.guarded(self.name, self.port.reset_input_buffer)
            self._write(bytes([SYNC]))
            try:
                b = self._read(1, "answer to the 0x7F sync byte", timeout=min(self.timeout, 1.0))[0]
            except SerialError:
                continue
            if b in (ACK, NACK):
                return
        raise SerialError(f"{self.name}: no bootloader answered the 0x7F sync byte ({attempts} tries); "
                          "is the board in bootloader mode, and the line 8E1 at the right baud rate?")

    def get(self) -> tuple[int, list[int]]:
        self._command(CMD_GET, "Get")
        n = self._read(1, "Get length")[0]
        body = self._read(n + 1, "Get reply")
        self._ack("Get")
        self.version, self.commands = body[0], list(body[1:])
        return self.version, self.commands

    def get_id(self) -> int:
        self._command(CMD_GET_ID, "Get ID")
        n = self._read(1, "Get ID length")[0]
        pid = self._read(n + 1, "Get ID reply")
        self._ack("Get ID")
        return int.from_bytes(pid[:2], "big")

    def read_memory(self, addr: int, n: int) -> bytes:
        out = bytearray()
        while n > 0:
            k = min(n, BLOCK)
            self._command(CMD_READ, f"Read Memory at 0x{addr:08x}")
            self._write(_address(addr))
            self._ack(f"the read address 0x{addr:08x}")
            self._write(bytes([k - 1, (k - 1) ^ 0xFF]))
            self._ack(f"a {k}-byte read")
            out += self._read(k, f"{k} bytes read at 0x{addr:08x}")
            addr, n = addr + k, n - k
        return bytes(out)

    def write_memory(self, addr: int, data: bytes) -> None:
        for off in range(0, len(data), BLOCK):
            block = data[off:off + BLOCK]
            block += b"\xff" * (-len(block) % 4)
            a = addr + off
            self._command(CMD_WRITE, f"Write Memory at 0x{a:08x}")
            self._write(_address(a))
            self._ack(f"the write address 0x{a:08x}")
            head = bytes([len(block) - 1])
            self._write(head + block + bytes([_xor(head + block)]))
            self._ack(f"the {len(block)} bytes written at 0x{a:08x}")

    def erase(self, pages: list[int] | None = None) -> None:
        """Extended Erase of `pages`, or a mass erase (None)."""
        if CMD_EXT_ERASE not in self.commands:
            raise SerialError(f"{self.name}: the bootloader has no Extended Erase (0x44); edgevio supports that one only.")
        self._command(CMD_EXT_ERASE, "Extended Erase")
        if pages is None:
            self._write(b"\xff\xff\x00")
        else:
            body = (len(pages) - 1).to_bytes(2, "big") + b"".join(p.to_bytes(2, "big") for p in pages)
            self._write(body + bytes([_xor(body)]))
        self._ack("the erase", timeout=max(self.timeout, 30.0))

    def go(self, addr: int) -> None:
        self._command(CMD_GO, "Go")
        self._write(_address(addr))
        self._ack(f"Go to 0x{addr:08x}")


def open_port(url: str, baud: int = 115200, timeout: float = 5.0):
    """The port at 8E1, as the bootloader requires."""
    return protocol.open_port(url, baud, timeout, parity="E")
