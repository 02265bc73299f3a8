"""Randomized step geometry (strides, asymmetric pads, dilations, groups, broadcast and
lower-rank operands, permutations, strided slices, negative axes), many branches per build,
bit-exact against the reference under ASan/UBSan in both rounding modes."""

from __future__ import annotations

import pytest

from edgevio.codegen import testmodels
from edgevio.commands.compile import compile_model
from edgevio.verify import verify_build


@pytest.mark.parametrize("seed", range(8))
def test_random_geometry_bit_exact(tmp_path, seed):
    rounding = "single" if seed % 2 else "double"
    p = testmodels.random_program(seed, rounding)
    (tmp_path / "prog").mkdir()
    p.save(tmp_path / "prog")
    compile_model(tmp_path / "prog", "host", tmp_path / "b", n_vectors=100, seed=seed)
    r = verify_build(tmp_path / "b", sanitize=True)
    assert r["vectors"] == 100 and len(r["outputs"]) == len(p.outputs)
    assert r["bytes_differing"] == 0, r["first_mismatch"]


@pytest.mark.arm
@pytest.mark.qemu
@pytest.mark.parametrize("seed", [0, 1])
def test_random_geometry_bit_exact_m55(tmp_path, seed):
    p = testmodels.random_program(seed, "single" if seed % 2 else "double")
    (tmp_path / "prog").mkdir()
    p.save(tmp_path / "prog")
    compile_model(tmp_path / "prog", "cortex-m55", tmp_path / "b", n_vectors=100, seed=seed)
    r = verify_build(tmp_path / "b", sim="qemu")
    assert r["vectors"] == 100 and r["bytes_differing"] == 0, r["first_mismatch"]
