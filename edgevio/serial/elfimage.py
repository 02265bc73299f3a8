"""The loadable bytes of a 32-bit little-endian ARM ELF: what a bootloader writes, where.

Only what flashing needs, read from the ELF, section and program headers and the symbol
table (no dependency): the bytes at their load addresses, and symbols' addresses (the
vector table the bootloader's Go command starts from)."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from edgevio.errors import UserError

PT_LOAD = 1
SHT_SYMTAB = 2


@dataclass
class Image:
    segments: list[tuple[int, bytes]]  # (load address, bytes), sorted by address
    entry: int
    symbols: dict[str, int]

    @property
    def size(self) -> int:
        return sum(len(d) for _, d in self.segments)


SHF_ALLOC = 0x2
SHT_NOBITS = 8


def load(path: str | Path) -> Image:
    """The allocated sections with contents (what objcopy -O binary takes), at their load
    addresses (a segment's physical address plus the section's offset in it), adjacent
    ones merged: the image's own header bytes that a segment may also map are left out."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"firmware image {path} does not exist.")
    data = path.read_bytes()
    if len(data) < 52 or data[:4] != b"\x7fELF":
        raise UserError(f"firmware image {path} is not an ELF file.")
    if data[4] != 1 or data[5] != 1:
        raise UserError(f"firmware image {path} is not a 32-bit little-endian ELF (a Cortex-M image is).")
    try:
        e_entry, e_phoff, e_shoff = struct.unpack_from("<III", data, 24)
        e_phentsize, e_phnum, e_shentsize, e_shnum = struct.unpack_from("<HHHH", data, 42)
        phdrs = [struct.unpack_from("<6I", data, e_phoff + i * e_phentsize) for i in range(e_phnum)]
        sections = [struct.unpack_from("<10I", data, e_shoff + i * e_shentsize) for i in range(e_shnum)] if e_shoff else []
        pieces = []
        for sh in sections:
            _name, sh_type, flags, addr, offset, size = sh[:6]
            if not (flags & SHF_ALLOC) or sh_type == SHT_NOBITS or size == 0:
                continue
            if offset + size > len(data):
                raise UserError(f"firmware image {path} is truncated (a section runs past the end of the file).")
            lma = addr
            for p_type, p_offset, _vaddr, p_paddr, p_filesz, _memsz in phdrs:
                if p_type == PT_LOAD and p_offset <= offset and offset + size <= p_offset + p_filesz:
                    lma = p_paddr + (offset - p_offset)
                    break
            pieces.append((lma, data[offset:offset + size]))
        symbols = _symbols(data, sections)
    except struct.error:
        raise UserError(f"firmware image {path} is truncated (its headers run past the end of the file).") from None
    if not pieces:
        raise UserError(f"firmware image {path} has no loadable bytes.")
    merged: list[tuple[int, bytes]] = []
    for addr, chunk in sorted(pieces):
        if merged and merged[-1][0] + len(merged[-1][1]) == addr:
            merged[-1] = (merged[-1][0], merged[-1][1] + chunk)
        else:
            merged.append((addr, chunk))
    return Image(merged, e_entry, symbols)


def _symbols(data: bytes, sections: list[tuple]) -> dict[str, int]:
    out: dict[str, int] = {}
    for sh in sections:
        if sh[1] != SHT_SYMTAB:
            continue
        str_off = sections[sh[6]][4]  # sh_link: the symbol names' string table
        for k in range(sh[5] // 16):  # sh_size / sizeof(Elf32_Sym)
            st_name, st_value = struct.unpack_from("<II", data, sh[4] + 16 * k)
            if st_name:
                end = data.index(b"\0", str_off + st_name)
                out[data[str_off + st_name:end].decode("ascii", "replace")] = st_value
    return out
