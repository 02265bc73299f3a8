"""Shared fixtures; tool-dependent tests skip with the reason printed."""

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


def pytest_collection_modifyitems(config, items):
    have_arm = shutil.which("arm-none-eabi-gcc") is not None
    have_qemu = shutil.which("qemu-system-arm") is not None
    for item in items:
        if "arm" in item.keywords and not have_arm:
            item.add_marker(pytest.mark.skip(reason="arm-none-eabi-gcc not installed (apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)"))
        if "qemu" in item.keywords and not have_qemu:
            item.add_marker(pytest.mark.skip(reason="qemu-system-arm not installed (apt-get install qemu-system-arm)"))


@pytest.fixture(scope="session")
def quantized_models(tmp_path_factory):
    """name -> (float path, calibration path, QDQ path) for every edgevio test model."""
    from edgevio import fileio, testmodels
    from edgevio.quant.quantize import quantize

    root = tmp_path_factory.mktemp("qmodels")
    out = {}
    for name in testmodels.NAMES:
        f, c, q = root / f"{name}.onnx", root / f"{name}.calib.npz", root / f"{name}.q.onnx"
        testmodels.export(name, f)
        fileio.write_npz(c, testmodels.calibration(name, 128))
        quantize(f, c, q, sqnr=False)
        out[name] = (f, c, q)
    return out
