"""verify --float / validate --float: the firmware's outputs against the float model, with
the five figures of ST's `stedgeai validate` (RMSE, MAE, max error, cosine, L2 relative)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edgevio import fileio
from edgevio import testmodels as torch_models
from edgevio.accuracy import METRICS, compare
from edgevio.codegen import testmodels
from edgevio.commands.compile import compile_model
from helpers import one_sentence, run_cli


def test_compare_definitions():
    ref = np.array([[3.0, 4.0], [0.0, 0.0]])
    pred = np.array([[3.0, 5.0], [0.0, -1.0]])
    m = compare(ref, pred)
    assert m["rmse"] == pytest.approx(np.sqrt(2 / 4)) and m["mae"] == pytest.approx(0.5)
    assert m["max_error"] == 1.0 and m["l2r"] == pytest.approx(np.sqrt(2) / 5)
    assert m["cosine"] == pytest.approx(29 / (5 * np.sqrt(35)))
    assert compare(np.zeros(3), np.zeros(3))["cosine"] == 1.0 and compare(np.zeros(3), np.ones(3))["l2r"] is None
    assert compare(ref, ref) == {"rmse": 0.0, "mae": 0.0, "max_error": 0.0, "cosine": pytest.approx(1.0), "l2r": 0.0}


@pytest.fixture(scope="module")
def user_build(tmp_path_factory):
    """A user's model (edgevio.testmodels' conv1d, not a zoo model): float, QDQ and a build."""
    root = tmp_path_factory.mktemp("float")
    q = testmodels.qdq_testmodel("conv1d", root)
    build = Path(compile_model(q, "host", root / "fw", n_vectors=40, seed=1)["out"])
    return root / "conv1d.onnx", q, build


def test_verify_float_cli(user_build, tmp_path):
    fp, q, build = user_build
    code, out = run_cli("verify", build, "--float", fp, "--no-placement", "--json", tmp_path / "v.json")
    assert code == 0, out
    r = json.loads((tmp_path / "v.json").read_text())["float"]
    assert r["samples"] == 40 and r["inputs"] == "the int8 test vectors, dequantized"
    (name, m), = r["outputs"].items()
    assert set(m) == set(METRICS) and f"{name}: rmse" in out and "l2r" in out
    # int8 against float: close, not equal (an identical pair would mean float was not run)
    assert m["rmse"] > 0 and m["cosine"] > 0.99 and 0 < m["l2r"] < 0.5
    assert m["max_error"] >= m["mae"] > 0
    # the same figures from onnxruntime's QDQ model on the same (dequantized) vectors: the
    # firmware's outputs were gathered in order (QDQ semantics agree on >= 99.7% of outputs)
    from edgevio.accuracy import float_inputs_for
    from edgevio.infer import run_onnxruntime
    from edgevio.verify import load_build

    _, program, _ = load_build(build)
    x, _ = float_inputs_for(program, fileio.read_npz(build / "vectors.npz"), None)
    ort = compare(run_onnxruntime(fp, x)[name], run_onnxruntime(q, x)[name])
    assert ort["rmse"] == pytest.approx(m["rmse"], rel=0.05) and ort["cosine"] == pytest.approx(m["cosine"], abs=1e-3)


def test_verify_float_on_float_inputs(user_build, tmp_path, monkeypatch):
    """--inputs in the calibration format: the float model sees those float values, read
    from the file once (the int8 vectors and the float feed come from one read)."""
    fp, q, build = user_build
    fileio.write_npz(tmp_path / "x.npz", torch_models.calibration("conv1d", 17, seed=5))
    from edgevio.verify import verify_build

    reads = []
    read_npz = fileio.read_npz
    monkeypatch.setattr(fileio, "read_npz", lambda path, *a, **k: reads.append(Path(path).name) or read_npz(path, *a, **k))
    r = verify_build(build, inputs_path=tmp_path / "x.npz", float_model=fp)["float"]
    assert r["samples"] == 17 and r["inputs"].startswith("float inputs of")
    assert all(m["cosine"] > 0.99 for m in r["outputs"].values())
    assert reads.count("x.npz") == 1, reads


def test_verify_float_refuses_wrong_models(user_build, tmp_path):
    fp, q, build = user_build
    code, out = run_cli("verify", build, "--float", q)
    assert code == 2 and "quantized (QDQ) model" in one_sentence(out)
    other = testmodels.qdq_testmodel("mlp", tmp_path).with_name("mlp.onnx")
    code, out = run_cli("verify", build, "--float", other)
    assert code == 2 and "per sample as (17,)" in one_sentence(out)
    code, out = run_cli("verify", build, "--float", tmp_path / "missing.onnx")
    assert code == 2 and "does not exist" in one_sentence(out)


def test_validate_float_over_a_serial_line(user_build):
    """validate --float on the device's outputs (a simulated harness on a pty): the same
    bytes as verify's firmware give the same five figures; a corrupted byte moves them."""
    from test_serial_validate import FakeHarness

    from edgevio.serial.validate import validate_build
    from edgevio.verify import load_build, verify_build

    fp, q, build = user_build
    want = verify_build(build, float_model=fp)["float"]
    for fault in (None, "wrong_byte"):
        dev = FakeHarness(load_build(build)[1], fault)
        dev.start()
        try:
            got = validate_build(build, port=dev.path, timeout=5, float_model=fp)["float"]
        finally:
            dev.close()
        assert got["samples"] == want["samples"] == 40
        if fault is None:
            assert got == want
        else:
            (name, m), = got["outputs"].items()
            assert m["rmse"] != want["outputs"][name]["rmse"] and m["mae"] != want["outputs"][name]["mae"]
