"""edgevio_arith.h against edgevio/refint/arith.py on 100k pseudo-random (x, M, shift) triples per
rounding mode, including extremes: host gcc with ASan/UBSan, and Cortex-M55 in QEMU."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from edgevio.refint import arith
from edgevio.sim import qemu

FW = Path(__file__).resolve().parents[1] / "firmware"
N, BLOCK, SEED = 100_000, 1000, 7
M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix(k: np.ndarray, seed: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = np.uint64(seed) + k * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _as_int32(u: np.ndarray) -> np.ndarray:
    return (u & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32).astype(np.int64)


def triples(wide: bool):
    """The generator of firmware/tests/arith_check.c, vectorized."""
    k = np.arange(N, dtype=np.uint64) * np.uint64(3)
    rx, rm, rs = (_splitmix(k + np.uint64(j), SEED) for j in (1, 2, 3))
    hi = _as_int32(rx >> np.uint64(32))
    sel = (rx & np.uint64(7)).astype(np.int64)
    x_ext = np.array([arith.INT32_MIN, arith.INT32_MAX, 0, -1, 1, arith.INT32_MIN + 1, 2**30, -(2**30)])
    x = hi.copy()
    x = np.where(sel == 4, hi >> 20, x)
    x = np.where(sel == 5, x_ext[((rx >> np.uint64(3)) & np.uint64(7)).astype(np.int64)], x)
    x = np.where(sel == 6, 2 * hi if wide else hi, x)
    x = np.where(sel == 7, np.fmod(hi, 32768), x)  # C '%' truncates
    msel = (rm & np.uint64(3)).astype(np.int64)
    mhi = (rm >> np.uint64(32)).astype(np.int64)
    m_ext = np.array([0, 2**30, arith.INT32_MAX, 1])
    m = 2**30 + (mhi & (2**30 - 1))
    m = np.where(msel == 2, mhi & 0x7FFFFFFF, m)
    m = np.where(msel == 3, m_ext[((rm >> np.uint64(3)) & np.uint64(3)).astype(np.int64)], m)
    s_ext = np.array([-31, 30, 0, -1, 1, 29, -30, 0])
    s = ((rs >> np.uint64(32)) % np.uint64(62)).astype(np.int64) - 31
    s = np.where((rs & np.uint64(3)) == 3, s_ext[((rs >> np.uint64(3)) & np.uint64(7)).astype(np.int64)], s)
    return x, m, s


def expected_lines(mve: bool = False) -> list[str]:
    """mve: the M55 build also prints mode 2, Helium double rounding on int32-saturated x."""
    lines = []
    modes = list(enumerate(arith.ROUNDING_MODES)) + ([(2, "double")] if mve else [])
    for mode, name in modes:
        x, m, s = triples(wide=(name == "double"))
        if mode == 2:
            x = np.clip(x, arith.INT32_MIN, arith.INT32_MAX)
        r = arith.multiply_by_quantized_multiplier(x, m, s, name)
        words = (r.astype(np.int64) & 0xFFFFFFFF).tolist()
        for b in range(0, N, BLOCK):
            h = 0xCBF29CE484222325
            for w in words[b:b + BLOCK]:
                h = ((h ^ w) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
            lines.append(f"H {mode} {b // BLOCK} {h:016x}")
    return lines + [f"DONE {N}"]


def test_generator_covers_extremes():
    x, m, s = triples(wide=True)
    assert x.min() < -(2**31) and x.max() > 2**31  # wide accumulators (add's sa + sb)
    assert {arith.INT32_MIN, arith.INT32_MAX}.issubset(set(x.tolist()))
    assert s.min() == -31 and s.max() == 30 and 0 in set(m.tolist())
    # the saturating paths really run: sat32 before SRDHM (double), sat32 of the result (single)
    r = arith.multiply_by_quantized_multiplier(x, m, s, "double")
    assert r.max() >= arith.INT32_MAX - 1 and r.min() <= arith.INT32_MIN + 1
    x, m, s = triples(wide=False)
    r = arith.multiply_by_quantized_multiplier(x, m, s, "single")
    assert (r == arith.INT32_MAX).any() and (r == arith.INT32_MIN).any()


def _compare(out: str, mve: bool = False) -> None:
    got = out.strip().splitlines()
    want = expected_lines(mve)
    bad = [(g, w) for g, w in zip(got, want) if g != w]
    assert len(got) == len(want), f"firmware printed {len(got)} lines, expected {len(want)}"
    assert not bad, f"{len(bad)} blocks differ, first: firmware {bad[0][0]!r} vs reference {bad[0][1]!r}"


def test_arith_host_sanitizers(tmp_path):
    exe = tmp_path / "arith"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2",
                    "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
                    f"-I{FW / 'boards'}", f"-I{FW / 'kernels'}", str(FW / "tests/arith_check.c"),
                    str(FW / "boards/host/board_host.c"), "-o", str(exe)], check=True, timeout=120)
    res = subprocess.run([str(exe), str(N), str(BLOCK), str(SEED)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""  # UBSan reports go to stderr
    _compare(res.stdout)


def build_m55(tmp_path: Path, sources: list[Path], name: str) -> Path:
    elf = tmp_path / f"{name}.elf"
    subprocess.run(["arm-none-eabi-gcc", "-mcpu=cortex-m55", "-mthumb", "-mfloat-abi=hard", "-O2",
                    "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic",
                    f"-I{FW / 'boards'}", f"-I{FW / 'boards/an547'}", f"-I{FW / 'kernels'}",
                    *map(str, sources), str(FW / "boards/an547/startup.c"), str(FW / "boards/an547/uart.c"),
                    "-T", str(FW / "boards/an547/link.ld"), "--specs=rdimon.specs", "-nostartfiles",
                    "-o", str(elf)], check=True, timeout=120)
    return elf


@pytest.mark.arm
@pytest.mark.qemu
def test_arith_cortex_m55_qemu(tmp_path):
    elf = build_m55(tmp_path, [FW / "tests/arith_check.c"], "arith")
    res = qemu.run(elf, [str(N), str(BLOCK), str(SEED)], timeout=120)
    assert not res.timed_out and res.returncode == 0, res.stderr
    _compare(res.stdout.decode(), mve=True)  # -mcpu=cortex-m55 has Helium: mode 2 too
