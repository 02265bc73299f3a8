"""`edgevio flash`: load a firmware ELF through the STM32 system bootloader (AN3155, see
bootloader.py), read every byte back, and start it.

Default image: the build's serial harness for the STM32N6570-DK (fw_n6dk_serial.elf,
linked into AXISRAM, loaded by the boot ROM in development boot mode), ready for
`edgevio validate --port`. Not yet run on silicon; the protocol is tested against a
simulated bootloader on a pseudo-terminal (tests/test_serial_flash.py).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from edgevio.errors import CheckFailed, UserError
from edgevio.serial import elfimage
from edgevio.serial.bootloader import Bootloader, open_port
from edgevio.serial.protocol import check_port
from edgevio.sim import make

ERASE_MODES = ("none", "mass")
DEFAULT_IMAGE = "fw_n6dk_serial.elf"


def _flash_image(image_path: str | Path, port: str, baud: int = 115200, timeout: float = 5.0,
                 erase: str = "none", verify: bool = True, go: bool = True) -> dict[str, Any]:
    """flash_build's load of one ELF (its port checked there)."""
    if erase not in ERASE_MODES:
        raise UserError(f"unknown erase mode {erase!r} (expected one of {', '.join(ERASE_MODES)}).")
    image = elfimage.load(image_path)
    start_addr = image.symbols.get("ev_vector_table", image.segments[0][0])
    ser = open_port(port, baud, timeout)
    t0 = time.monotonic()
    try:
        bl = Bootloader(ser, port, timeout)
        bl.sync()
        version, commands = bl.get()
        pid = bl.get_id()
        if erase == "mass":
            bl.erase(None)
        for addr, data in image.segments:
            bl.write_memory(addr, data)
        mismatch = None
        if verify:
            for addr, data in image.segments:
                back = bl.read_memory(addr, len(data))
                if back != data:
                    i = next(k for k, (a, b) in enumerate(zip(back, data)) if a != b)
                    mismatch = {"address": addr + i, "wrote": data[i], "read": back[i]}
                    break
        if mismatch is None and go:
            bl.go(start_addr)
    finally:
        ser.close()
    report = {"image": str(image_path), "port": port, "bootloader_version": f"{version >> 4}.{version & 15}",
              "commands": [f"0x{c:02x}" for c in commands], "product_id": f"0x{pid:03x}",
              "segments": [{"address": f"0x{a:08x}", "bytes": len(d)} for a, d in image.segments],
              "bytes": image.size, "erase": erase, "verified": verify and mismatch is None,
              "started_at": f"0x{start_addr:08x}" if go and mismatch is None else None,
              "seconds": round(time.monotonic() - t0, 3), "mismatch": mismatch}
    if mismatch is not None:
        raise CheckFailed(f"{port}: read-back differs at 0x{mismatch['address']:08x} (wrote 0x{mismatch['wrote']:02x}, "
                          f"read 0x{mismatch['read']:02x}); the board was not started.")
    return report


BUILDABLE_IMAGES = ("fw_m55.elf", "fw_m55_embedded.elf", "fw_n6dk.elf", "fw_m55_serial.elf", "fw_n6dk_serial.elf")


def _build_target(build: Path) -> str:
    """The target a build directory was compiled for, as its build.json says."""
    from edgevio import fileio

    try:
        return str(fileio.json_loads((build / "build.json").read_text()).get("target", "an unknown target"))
    except (OSError, ValueError, AttributeError):
        return "an unknown target"


def flash_build(target: str | Path, port: str, image: str | None = None, **kw) -> dict[str, Any]:
    """Flash a build directory's image (default fw_n6dk_serial.elf, built if missing) or an ELF file."""
    check_port(port)  # before any work: some of pyserial's URL handlers write files
    target = Path(target)
    if target.is_dir():
        if not (target / "build.json").is_file():
            raise UserError(f"{target} is not an edgevio build directory (no build.json); run `edgevio compile` first.")
        name = image or DEFAULT_IMAGE
        if not (target / name).is_file():
            # only an image the Makefile links may be built: any other name would run some
            # other rule (`--image fw_clean.elf` was `make clean`, deleting the binaries)
            if name not in BUILDABLE_IMAGES:
                raise UserError(f"image {name} does not exist in {target}, and make builds only "
                                f"{', '.join(BUILDABLE_IMAGES)}; name one of those or an existing ELF.")
            rule = name.removeprefix("fw_").removesuffix(".elf").replace("_", "-")
            makefile = target / "Makefile"
            if makefile.is_file() and f"\n{rule}:" not in "\n" + makefile.read_text(errors="replace"):
                raise UserError(f"{target} was compiled for {_build_target(target)}, whose firmware has no {name} "
                                f"(make {rule}) to flash; compile for a target whose boards include it (--target stm32n6-npu for the N6570-DK images), or pass an ELF.")
            make.build(target, rule)
        return _flash_image(target / name, port, **kw)
    return _flash_image(target, port, **kw)
