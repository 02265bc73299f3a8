"""`make demo` passes relative build directories: the QEMU run must find the ELF from its
own working directory (it once failed with 'No such file or directory')."""

import subprocess

import pytest

from edgevio.commands.compile import compile_model
from edgevio.verify import verify_build


@pytest.mark.arm
@pytest.mark.qemu
def test_verify_qemu_with_a_relative_build_dir(quantized_models, tmp_path, monkeypatch):
    _, _, qpath = quantized_models["mlp"]
    monkeypatch.chdir(tmp_path)
    compile_model(qpath, "cortex-m55", "fw", n_vectors=4)
    subprocess.run(["make", "-s", "-C", "fw", "m55"], check=True, capture_output=True, timeout=300)
    report = verify_build("fw", sim="qemu")
    assert report["vectors"] == 4 and report["bytes_differing"] == 0
