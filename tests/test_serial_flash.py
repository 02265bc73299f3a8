"""edgevio flash: the AN3155 bootloader client against a simulated STM32 bootloader on a
pseudo-terminal (memory model, checksums, NACKs, silence), and the ELF reader against
arm-none-eabi-objcopy on a real build."""

from __future__ import annotations

import json
import os
import subprocess
import threading
from functools import reduce

import pytest
from click.testing import CliRunner

from edgevio.cli import cli as main
from helpers import allops_build
from edgevio.serial import elfimage
from edgevio.serial.bootloader import ACK, NACK, Bootloader, open_port
from edgevio.serial.protocol import SerialError

RAM = (0x34000000, 0x34200000)
FLASH = (0x08000000, 0x08010000)
PAGE = 2048


def _xor(data) -> int:
    return reduce(lambda a, b: a ^ b, data, 0)


class SimBootloader(threading.Thread):
    """AN3155's device side on the master of a pty: RAM writable, flash writable only where
    erased (0xFF), checksums and complements checked (NACK otherwise). `fault`: "silent",
    "nack_write", or "corrupt" (read-back flips a bit)."""

    COMMANDS = [0x00, 0x01, 0x02, 0x11, 0x21, 0x31, 0x44]

    def __init__(self, fault: str | None = None):
        super().__init__(daemon=True)
        self.fault = fault
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)
        self.mem: dict[int, int] = {}
        self.go_address = None
        self.synced = False

    def _read(self, n):
        buf = b""
        while len(buf) < n:
            buf += os.read(self.master, n - len(buf))
        return buf

    def _send(self, data):
        os.write(self.master, bytes(data))

    def _byte(self, addr):
        if FLASH[0] <= addr < FLASH[1]:
            return self.mem.get(addr, 0xFF)
        return self.mem.get(addr, 0x00)

    def _address(self):
        raw = self._read(5)
        if _xor(raw[:4]) != raw[4]:
            return None
        addr = int.from_bytes(raw[:4], "big")
        ok = any(lo <= addr < hi for lo, hi in (RAM, FLASH))
        return addr if ok else None

    def run(self):
        try:
            self._serve()
        except OSError:
            pass  # the test closed the pty

    def _serve(self):
        while True:
            b = self._read(1)[0]
            if self.fault == "silent":
                continue
            if not self.synced:
                if b == 0x7F:
                    self.synced = True
                    self._send([ACK])
                continue
            if b == 0x7F:  # a repeated sync once synchronized
                self._send([NACK])
                continue
            if self._read(1)[0] != b ^ 0xFF:
                self._send([NACK])
                continue
            if b not in self.COMMANDS:
                self._send([NACK])
                continue
            self._send([ACK])
            if b == 0x00:
                self._send([len(self.COMMANDS), 0x31] + self.COMMANDS + [ACK])
            elif b == 0x02:
                self._send([0x01, 0x04, 0x86, ACK])
            elif b == 0x11:
                addr = self._address()
                if addr is None:
                    self._send([NACK])
                    continue
                self._send([ACK])
                n, comp = self._read(2)
                if n ^ 0xFF != comp:
                    self._send([NACK])
                    continue
                self._send([ACK])
                data = [self._byte(addr + i) for i in range(n + 1)]
                if self.fault == "corrupt" and n > 8:
                    data[7] ^= 0x04
                self._send(data)
            elif b == 0x31:
                addr = self._address()
                if addr is None:
                    self._send([NACK])
                    continue
                self._send([ACK])
                n = self._read(1)[0]
                data = self._read(n + 1)
                check = self._read(1)[0]
                flash_busy = FLASH[0] <= addr < FLASH[1] and any(self._byte(addr + i) != 0xFF for i in range(len(data)))
                if check != _xor(bytes([n]) + data) or (n + 1) % 4 or self.fault == "nack_write" or flash_busy:
                    self._send([NACK])
                    continue
                for i, v in enumerate(data):
                    self.mem[addr + i] = v
                self._send([ACK])
            elif b == 0x44:
                head = self._read(2)
                if head == b"\xff\xff":
                    self._read(1)
                    for k in [k for k in self.mem if FLASH[0] <= k < FLASH[1]]:
                        del self.mem[k]
                    self._send([ACK])
                    continue
                count = int.from_bytes(head, "big") + 1
                pages = self._read(2 * count)
                if self._read(1)[0] != _xor(head + pages):
                    self._send([NACK])
                    continue
                for i in range(count):
                    page = int.from_bytes(pages[2 * i:2 * i + 2], "big")
                    for k in range(FLASH[0] + page * PAGE, FLASH[0] + (page + 1) * PAGE):
                        self.mem.pop(k, None)
                self._send([ACK])
            elif b == 0x21:
                addr = self._address()
                self._send([ACK] if addr is not None else [NACK])
                if addr is not None:
                    self.go_address = addr
                    return  # the application runs: the bootloader is gone

    def close(self):
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def sim():
    devices = []

    def start(fault=None):
        dev = SimBootloader(fault)
        dev.start()
        devices.append(dev)
        return dev

    yield start
    for d in devices:
        d.close()


@pytest.fixture(scope="module")
def n6_build(tmp_path_factory):
    return allops_build(tmp_path_factory.mktemp("flash"), "stm32n6-npu", n_vectors=4)


def test_client_commands_against_the_simulated_bootloader(sim):
    dev = sim()
    ser = open_port(dev.path, timeout=2)
    try:
        bl = Bootloader(ser, "pty", timeout=2)
        bl.sync()
        version, commands = bl.get()
        assert version == 0x31 and 0x31 in commands and bl.get_id() == 0x486
        payload = bytes(range(256)) * 2 + b"\x01\x02\x03"  # 3 blocks, the last padded to 4 bytes
        bl.write_memory(RAM[0] + 0x100, payload)
        assert bl.read_memory(RAM[0] + 0x100, len(payload)) == payload
        bl.write_memory(FLASH[0], b"\x00" * 8)
        with pytest.raises(SerialError, match="refused the 8 bytes written at 0x08000000"):
            bl.write_memory(FLASH[0], b"\x11" * 8)  # not erased
        bl.erase([0])
        bl.write_memory(FLASH[0], b"\x11" * 8)
        bl.erase(None)
        assert bl.read_memory(FLASH[0], 8) == b"\xff" * 8
        with pytest.raises(SerialError, match="refused the read address"):
            bl.read_memory(0x60000000, 4)  # outside every region
    finally:
        ser.close()


@pytest.mark.arm
def test_elf_image_bytes_equal_objcopy_binary(n6_build):
    subprocess.run(["make", "-s", "-C", str(n6_build), "n6dk-serial"], check=True, timeout=300)
    elf = n6_build / "fw_n6dk_serial.elf"
    image = elfimage.load(elf)
    binary = n6_build / "fw.bin"
    subprocess.run(["arm-none-eabi-objcopy", "-O", "binary", str(elf), str(binary)], check=True)
    base = image.segments[0][0]
    flat = bytearray(max(a + len(d) for a, d in image.segments) - base)
    for a, d in image.segments:
        flat[a - base:a - base + len(d)] = d
    assert bytes(flat) == binary.read_bytes()
    assert image.symbols["ev_vector_table"] == base == 0x34180400


@pytest.mark.arm
def test_flash_a_build_loads_reads_back_and_starts_it(n6_build, sim, tmp_path):
    dev = sim()
    res = CliRunner().invoke(main, ["flash", str(n6_build), "--port", dev.path, "--timeout", "2",
                                    "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    assert "read back identical" in res.output and "started at 0x34180400" in res.output
    image = elfimage.load(n6_build / "fw_n6dk_serial.elf")
    for addr, data in image.segments:
        assert bytes(dev.mem[addr + i] for i in range(len(data))) == data
    dev.join(timeout=5)
    assert dev.go_address == 0x34180400
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["verified"] and r["product_id"] == "0x486" and r["bytes"] == image.size


@pytest.mark.arm
@pytest.mark.parametrize("fault,code,message", [
    ("corrupt", 1, "read-back differs at 0x34180407"),
    ("nack_write", 2, "refused the 256 bytes written at 0x34180400"),
    ("silent", 2, "no bootloader answered the 0x7F sync byte"),
])
def test_flash_faults(n6_build, sim, fault, code, message):
    subprocess.run(["make", "-s", "-C", str(n6_build), "n6dk-serial"], check=True, timeout=300)
    dev = sim(fault)
    res = CliRunner().invoke(main, ["flash", str(n6_build), "--port", dev.path, "--timeout", "1"])
    assert res.exit_code == code, res.output
    assert message in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert dev.go_address is None


def test_flash_bad_input_is_exit_2(tmp_path):
    not_elf = tmp_path / "x.elf"
    not_elf.write_bytes(b"hello")
    for args in (["flash", str(not_elf), "--port", "loop://"],
                 ["flash", str(tmp_path), "--port", "loop://"]):  # a directory without build.json
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2, res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1


@pytest.mark.parametrize("port", ["spy://loop://?file={tmp}/notes.txt", "hwgrep://.*", "socket://example.com:9"])
def test_library_entry_points_refuse_a_port_before_any_work(tmp_path, port):
    """flash_build and validate_build check --port first: the build directory here does not
    exist, so an answer about it would mean work was done with the port unchecked."""
    from edgevio.serial.flash import flash_build
    from edgevio.serial.validate import validate_build

    port = port.format(tmp=tmp_path)
    for call in (lambda: flash_build(tmp_path / "nobuild", port), lambda: validate_build(tmp_path / "nobuild", port)):
        with pytest.raises(SerialError, match="is refused"):
            call()
    assert not (tmp_path / "notes.txt").exists()


def test_a_silent_bootloader_times_out_in_one_sentence():
    class Silent:  # a port that never answers
        def read(self, n):
            return b""

        def write(self, data):
            return len(data)

    with pytest.raises(SerialError, match=r"^silent: the bootloader sent no answer to Get within 0\.2 s \(is the "
                                          r"board in bootloader mode\?\)\.$"):
        Bootloader(Silent(), "silent", timeout=0.2).get()
