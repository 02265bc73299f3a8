"""quantize / infer through the CLI: reports, determinism, and bad input (exit 2, one
sentence, no traceback, nothing written)."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from edgevio import fileio, testmodels
from edgevio.cli import cli


def run(args):
    res = CliRunner().invoke(cli, [str(a) for a in args])
    return res.exit_code, res.output


def test_quantize_report_and_determinism(quantized_models, tmp_path):
    f, c, _ = quantized_models["conv1d"]
    code, out = run(["quantize", f, "--calib", c, "-o", tmp_path / "a.onnx", "--json", tmp_path / "r.json"])
    assert code == 0, out
    assert "SQNR" in out and "/c1/Conv" in out
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["quantized_nodes"] == rep["nodes"] and rep["float_nodes"] == []
    for t in rep["tensors"].values():
        assert t["scale"] > 0 and -128 <= t["zero_point"] <= 127 and t["range"][0] <= t["range"][1]
    assert rep["output_sqnr_db"]["y"] > 25.0  # int8 of a small conv net: ~40 dB measured
    assert all(layer["sqnr_db"] > 20.0 for layer in rep["layers"].values())
    code, _ = run(["quantize", f, "--calib", c, "-o", tmp_path / "b.onnx"])
    assert code == 0 and (tmp_path / "a.onnx").read_bytes() == (tmp_path / "b.onnx").read_bytes()


@pytest.mark.parametrize("method", ["minmax", "percentile", "entropy"])
def test_other_methods_quantize(quantized_models, tmp_path, method):
    f, c, _ = quantized_models["mlp"]
    code, out = run(["quantize", f, "--calib", c, "-o", tmp_path / "m.onnx", "--method", method, "--json", tmp_path / "r.json"])
    assert code == 0, out
    assert json.loads((tmp_path / "r.json").read_text())["output_sqnr_db"]["y"] > 15.0


def test_unquantizable_op_is_left_float_and_refused_by_lowering(tmp_path):
    import torch

    class WithLSTM(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv1d(6, 8, 3, padding=1)
            self.lstm = torch.nn.LSTM(8, 8, batch_first=True)
            self.fc = torch.nn.Linear(8, 3)

        def forward(self, x):
            h, _ = self.lstm(torch.relu(self.conv(x)).transpose(1, 2))
            return self.fc(h[:, -1])

    torch.manual_seed(0)
    f = tmp_path / "lstm.onnx"
    torch.onnx.export(WithLSTM().eval(), (torch.zeros(1, 6, 20),), str(f), input_names=["x"], output_names=["y"],
                      opset_version=17, dynamo=False)
    fileio.write_npz(tmp_path / "c.npz", {"x": np.random.default_rng(0).standard_normal((16, 6, 20)).astype(np.float32)})
    code, out = run(["quantize", f, "--calib", tmp_path / "c.npz", "-o", tmp_path / "q.onnx", "--json", tmp_path / "r.json"])
    assert code == 0, out
    rep = json.loads((tmp_path / "r.json").read_text())
    assert any(x["op"] == "LSTM" for x in rep["float_nodes"]) and "left in float" in out
    code, out = run(["infer", tmp_path / "q.onnx", "--inputs", tmp_path / "c.npz", "-o", tmp_path / "y.npz"])
    assert code == 2 and "LSTM" in out and "Traceback" not in out
    assert not (tmp_path / "y.npz").exists()
    code, out = run(["infer", tmp_path / "q.onnx", "--inputs", tmp_path / "c.npz", "-o", tmp_path / "y.npz", "--engine", "ort"])
    assert code == 0, out  # onnxruntime runs the float island


def test_infer_engines_agree(quantized_models, tmp_path):
    f, c, q = quantized_models["depthwise_pools"]
    fileio.write_npz(tmp_path / "x.npz", testmodels.calibration("depthwise_pools", 64, seed=11))
    for engine in ("ref", "ort"):
        code, out = run(["infer", q, "--inputs", tmp_path / "x.npz", "-o", tmp_path / f"{engine}.npz", "--engine", engine])
        assert code == 0, out
    a, b = fileio.read_npz(tmp_path / "ref.npz")["y"], fileio.read_npz(tmp_path / "ort.npz")["y"]
    assert a.shape == b.shape == (64, 5)
    step = 1.0 / 256.0  # softmax output grid
    assert np.abs(a - b).max() <= step * 1.01 and np.mean(a == b) >= 0.98


def _bad_inputs(tmp_path, good_model, good_calib):
    trunc = tmp_path / "trunc.onnx"
    trunc.write_bytes(good_model.read_bytes()[:200])
    text = tmp_path / "notonnx.onnx"
    text.write_text("hello, this is not a model\n")
    wrong = tmp_path / "wrong.npz"
    fileio.write_npz(wrong, {"other_name": np.zeros((4, 6, 50), np.float32)})
    badshape = tmp_path / "badshape.npz"
    fileio.write_npz(badshape, {"x": np.zeros((4, 7), np.float32)})
    broken_npz = tmp_path / "broken.npz"
    broken_npz.write_bytes(b"PK\x03\x04garbage")
    return [
        ([trunc, good_calib], "trunc.onnx"),
        ([text, good_calib], "notonnx.onnx"),
        ([tmp_path / "missing.onnx", good_calib], "missing.onnx"),
        ([good_model, wrong], "'x'"),
        ([good_model, badshape], "per-sample shape"),
        ([good_model, broken_npz], "broken.npz"),
        ([good_model, tmp_path / "nocalib.npz"], "nocalib.npz"),
    ]


def test_quantize_bad_input_exits_2_without_output(quantized_models, tmp_path):
    f, c, _ = quantized_models["conv1d"]
    out_path = tmp_path / "out.onnx"
    for (model, calib), needle in _bad_inputs(tmp_path, f, c):
        code, out = run(["quantize", model, "--calib", calib, "-o", out_path])
        assert code == 2, (model, calib, out)
        assert needle in out and "Traceback" not in out and len(out.strip().splitlines()) == 1, out
        assert not out_path.exists()


def test_failed_run_keeps_the_earlier_good_output(quantized_models, tmp_path):
    f, c, _ = quantized_models["conv1d"]
    out_path = tmp_path / "out.onnx"
    assert run(["quantize", f, "--calib", c, "-o", out_path])[0] == 0
    good = out_path.read_bytes()
    bad = tmp_path / "bad.npz"
    fileio.write_npz(bad, {"x": np.zeros((3, 2), np.float32)})
    assert run(["quantize", f, "--calib", bad, "-o", out_path])[0] == 2
    assert out_path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npz", "out.onnx"]  # no temp files left


def test_infer_bad_input(quantized_models, tmp_path):
    f, c, q = quantized_models["conv1d"]
    code, out = run(["infer", f, "--inputs", c, "-o", tmp_path / "y.npz"])  # a float model
    assert code == 2 and "float model" in out
    for (model, inputs), needle in _bad_inputs(tmp_path, q, c):
        code, out = run(["infer", model, "--inputs", inputs, "-o", tmp_path / "y.npz"])
        assert code == 2 and "Traceback" not in out, out
    assert not (tmp_path / "y.npz").exists()
