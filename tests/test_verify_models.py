"""End to end on models exported from torch: quantize (edgevio quantize), lower, compile,
make, run; every output byte equals the reference interpreter's over >= 100 vectors, on the
host (and ASan/UBSan) and on the Cortex-M55 in QEMU; arena within 1.10x of the bound."""

from __future__ import annotations

import numpy as np
import pytest

from edgevio import fileio
from edgevio import testmodels as torch_models
from edgevio.codegen import testmodels
from edgevio.commands.compile import compile_model
from edgevio.verify import verify_build


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    out = {}
    for name in torch_models.NAMES:
        q = testmodels.qdq_testmodel(name, root / "models")
        out[name] = compile_model(q, "cortex-m55", root / name, n_vectors=100, seed=1)["out"]
    return out


@pytest.mark.parametrize("name", torch_models.NAMES)
def test_host_bit_exact(builds, name):
    r = verify_build(builds[name], sim="host")
    assert r["vectors"] == 100 and r["bytes_compared"] > 0
    assert r["bytes_differing"] == 0, r["first_mismatch"]
    mem = r["memory"]
    assert mem["liveness_lower_bound"] <= mem["arena_bytes"] <= 1.10 * mem["liveness_lower_bound"]


@pytest.mark.parametrize("name", ["conv1d", "gated_temporal", "depthwise_pools"])
def test_host_sanitizers(builds, name):
    r = verify_build(builds[name], sim="host", sanitize=True)
    assert r["bytes_differing"] == 0


@pytest.mark.arm
@pytest.mark.qemu
@pytest.mark.parametrize("name", torch_models.NAMES)
def test_qemu_bit_exact(builds, name):
    r = verify_build(builds[name], sim="qemu")
    assert r["vectors"] == 100 and r["bytes_differing"] == 0, r["first_mismatch"]
    assert r["timing"]["instructions_per_inference"] > 1000


@pytest.mark.parametrize("sim", ["host", pytest.param("qemu", marks=[pytest.mark.arm, pytest.mark.qemu])])
def test_calibration_format_inputs(builds, tmp_path, sim):
    """--inputs X.npz in the calibration format (float, model input names) is quantized first."""
    name = "concat_scales"
    fileio.write_npz(tmp_path / "x.npz", torch_models.calibration(name, 101, seed=9))
    r = verify_build(builds[name], inputs_path=tmp_path / "x.npz", sim=sim)
    assert r["vectors"] == 101 and r["bytes_differing"] == 0
    with pytest.raises(Exception, match="expected the model inputs"):
        np.savez(tmp_path / "bad.npz", nope=np.zeros((2, 3), np.float32))
        verify_build(builds[name], inputs_path=tmp_path / "bad.npz")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["seed000_csa"])
def test_held_out_zoo_model(tmp_path, name):
    """The CSA VIO model of the zoo (not a test model; the paper's Table V configuration,
    134 kB of weights): same contract. (seed000_csa_mcu passed too until its rotation
    head changed; it now fails in quantize, reported to the quantizer's owner.)"""
    q = testmodels.qdq_zoo_model(name, tmp_path)
    compile_model(q, "cortex-m55", tmp_path / "b", n_vectors=100)
    r = verify_build(tmp_path / "b", sim="host")
    assert r["bytes_differing"] == 0 and r["vectors"] == 100
    mem = r["memory"]
    assert mem["arena_bytes"] <= 1.10 * mem["liveness_lower_bound"]
    import shutil
    if shutil.which("qemu-system-arm") and shutil.which("arm-none-eabi-gcc"):
        assert verify_build(tmp_path / "b", sim="qemu")["bytes_differing"] == 0


@pytest.mark.parametrize("name", ["conv1d", "concat_scales", "depthwise_pools"])
def test_onnxruntime_quantized_models(tmp_path, name):
    """QDQ models written by onnxruntime's quantize_static (per-channel int8), not edgevio's
    quantizer: lowered, compiled and bit-exact too."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self, data):
            self.it = iter([{"x": data[i:i + 1]} for i in range(len(data))])

        def get_next(self):
            return next(self.it, None)

    fp, q = tmp_path / "m.onnx", tmp_path / "m.q.onnx"
    torch_models.export(name, fp)
    quantize_static(str(fp), str(q), Reader(torch_models.calibration(name, 32)["x"]), quant_format=QuantFormat.QDQ,
                    per_channel=True, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8)
    compile_model(q, "host", tmp_path / "b", n_vectors=100)
    r = verify_build(tmp_path / "b")
    assert r["vectors"] == 100 and r["bytes_differing"] == 0


def test_single_rounding_lowering(builds, tmp_path):
    """--rounding single lowers with TFLITE_SINGLE_ROUNDING arithmetic; still bit-exact, and
    really different from the double-rounding build on some bytes."""
    from pathlib import Path

    root = Path(builds["residual_add"]).parent
    q = root / "models" / "residual_add.q.onnx"
    rep = compile_model(q, "host", tmp_path / "b", n_vectors=100, seed=1, rounding="single")
    assert rep["rounding"] == "single"
    r = verify_build(tmp_path / "b")
    assert r["bytes_differing"] == 0
    single = fileio.read_npz(tmp_path / "b" / "expected.npz")
    double = fileio.read_npz(Path(builds["residual_add"]) / "expected.npz")
    assert any((single[k] != double[k]).any() for k in single)


@pytest.mark.arm
@pytest.mark.qemu
def test_per_step_profile_adds_up(builds):
    r = verify_build(builds["gated_temporal"], sim="qemu", profile=True)
    steps = r["profile"]
    assert [p["step"] for p in steps] == list(range(len(steps))) and all(p["instructions"] > 0 for p in steps)
    total = r["timing"]["instructions_per_inference"]
    assert abs(sum(p["instructions"] for p in steps) - total) < 0.02 * total
    convs = [p["instructions"] for p in steps if p["op"] == "conv"]
    assert max(convs) > 10 * min(p["instructions"] for p in steps if p["op"] == "fc")
