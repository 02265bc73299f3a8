"""int16 outputs at the edges (review of issue 13):

1. verify localizes a mismatching int16 step in int16 elements: its index and int16 values
   (a byte index raised ValueError or named the wrong element).
2. quantize widens only producers the lowering accepts (a Gemm with alpha 2 stays int8,
   with the reason); a QDQ model whose int16 output an unlowerable node writes is reported
   by check as a cpu step and refused by compile in one sentence.
3. check on a target with no NPU gives int16 steps its table's reason, not the Neural-ART's.
4. a graph output that is also a graph input is refused in one sentence (exit 2); an
   Identity of the input as an output quantizes and compiles.
"""

from __future__ import annotations

import hashlib
import json
import re

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

from edgevio import fileio, testmodels
from edgevio.cli import cli
from edgevio.commands.compile import compile_model
from edgevio.quant.quantize import quantize
from edgevio.verify import verify_build

pytest.importorskip("torch")


@pytest.fixture(scope="module")
def mlp16(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlp16")
    testmodels.export("mlp", root / "mlp.onnx")
    fileio.write_npz(root / "c.npz", testmodels.calibration("mlp", 64))
    quantize(root / "mlp.onnx", root / "c.npz", root / "mlp.q.onnx", output_bits=16, sqnr=False)
    return root / "mlp.q.onnx"


def _tampered_build(q, out, channel):
    """A host build whose last fc (int16 output, 7 values) has one bias changed in weights.c."""
    compile_model(q, "host", out, n_vectors=4, seed=1)
    w = (out / "weights.c").read_text()
    m = re.search(r"Gemm_bias\[7\] EV_WEIGHTS = \{\s*([^}]*)\}", w)
    vals = [int(v) for v in m.group(1).split(",")]
    vals[channel] += 3_000_000
    w = w[:m.start(1)] + ", ".join(map(str, vals)) + "\n" + w[m.end(1):]
    (out / "weights.c").write_text(w)
    j = json.loads((out / "build.json").read_text())
    j["sources_sha256"]["weights.c"] = hashlib.sha256(w.encode()).hexdigest()
    (out / "build.json").write_text(json.dumps(j))
    return out


@pytest.mark.parametrize("channel", [6, 1])
def test_localize_reports_int16_elements(mlp16, tmp_path, channel):
    r = verify_build(_tampered_build(mlp16, tmp_path / "b", channel), sim="host")  # channel 6: ValueError today
    assert r["bytes_differing"] > 0
    where = r["first_mismatch"]
    assert where["op"] == "fc" and where["index"] == [0, channel], where  # channel 1: [0, 2] today (a byte index)
    assert abs(where["firmware"] - where["reference"]) > 127, where  # int16 values, not bytes


def _gemm_alpha(tmp_path):
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((6, 4)).astype(np.float32), "W")
    g = helper.make_graph([helper.make_node("Gemm", ["x", "W"], ["y"], alpha=2.0)], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 6])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])], [w])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, tmp_path / "g.onnx")
    fileio.write_npz(tmp_path / "g.npz", {"x": rng.standard_normal((32, 6)).astype(np.float32)})
    return tmp_path / "g.onnx", tmp_path / "g.npz"


@pytest.mark.parametrize("bits", [8, 16])
def test_check_reports_an_unlowerable_output_producer_as_a_cpu_step(tmp_path, bits):
    fp, calib = _gemm_alpha(tmp_path)
    quantize(fp, calib, tmp_path / "q.onnx", output_bits=bits, sqnr=False)
    res = CliRunner().invoke(cli, ["check", str(tmp_path / "q.onnx")])
    assert res.exit_code == 0, res.output  # bits 16: exit 2 "writes the int16 tensor ... with a cpu step"
    assert "alpha=2.0" in res.output


def test_check_on_a_cpu_target_does_not_blame_the_neural_art(mlp16, tmp_path):
    res = CliRunner().invoke(cli, ["check", str(mlp16), "--target", "cortex-m55", "--json", str(tmp_path / "r.json")])
    rep = json.loads((tmp_path / "r.json").read_text())
    reasons = [r for s in rep["steps"] for r in s["reasons"]]
    assert not any("Neural-ART" in r for r in reasons), reasons


def test_quantize_keeps_an_unlowerable_producer_int8(tmp_path):
    fp, calib = _gemm_alpha(tmp_path)
    rep = quantize(fp, calib, tmp_path / "q.onnx", output_bits=16, sqnr=False)
    assert rep["int16_outputs"] == [] and "alpha=2.0" in rep["int8_outputs"]["y"], rep["int8_outputs"]


def test_check_reports_an_int16_cpu_step_and_compile_refuses(tmp_path, monkeypatch):
    """A QDQ model whose int16 output an unlowerable node writes (as another quantizer may
    write it): check reports the cpu step, compile refuses in one sentence."""
    from edgevio.quant import qdq

    fp, calib = _gemm_alpha(tmp_path)
    monkeypatch.setattr(qdq, "wide_producer_refusal", lambda node, consts: None)
    assert quantize(fp, calib, tmp_path / "q.onnx", output_bits=16, sqnr=False)["int16_outputs"] == ["y"]
    res = CliRunner().invoke(cli, ["check", str(tmp_path / "q.onnx"), "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0 and "alpha=2.0" in res.output, res.output
    steps = json.loads((tmp_path / "r.json").read_text())["steps"]
    assert [s["op"] for s in steps] == ["cpu"], steps
    res = CliRunner().invoke(cli, ["compile", str(tmp_path / "q.onnx"), "-o", str(tmp_path / "b")])
    assert res.exit_code == 2 and res.output.count("error:") == 1 and "alpha=2.0" in res.output, res.output


def _passthrough(tmp_path, identity: bool):
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((6, 4)).astype(np.float32), "W")
    nodes = [helper.make_node("Gemm", ["x", "W"], ["y"])] + ([helper.make_node("Identity", ["x"], ["x2"])] if identity else [])
    second = "x2" if identity else "x"
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 6])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4]),
                           helper.make_tensor_value_info(second, TensorProto.FLOAT, [1, 6])], [w])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, tmp_path / "g.onnx")
    fileio.write_npz(tmp_path / "g.npz", {"x": rng.standard_normal((32, 6)).astype(np.float32)})
    return tmp_path / "g.onnx", tmp_path / "g.npz"


@pytest.mark.parametrize("bits", ["8", "16"])
def test_quantize_refuses_an_output_that_is_an_input(tmp_path, bits):
    fp, calib = _passthrough(tmp_path, identity=False)
    res = CliRunner().invoke(cli, ["quantize", str(fp), "--calib", str(calib), "-o", str(tmp_path / "q.onnx"),
                                   "--output-bits", bits])
    assert res.exit_code == 2, res.output
    assert res.output.count("error:") == 1 and "'x' is also a model input" in res.output, res.output
    assert not (tmp_path / "q.onnx").exists()


@pytest.mark.parametrize("bits", [8, 16])
def test_an_identity_of_an_input_as_output_compiles(tmp_path, bits):
    fp, calib = _passthrough(tmp_path, identity=True)
    rep = quantize(fp, calib, tmp_path / "q.onnx", output_bits=bits, sqnr=False)
    assert rep["int16_outputs"] == (["y"] if bits == 16 else []), rep
    res = CliRunner().invoke(cli, ["compile", str(tmp_path / "q.onnx"), "-o", str(tmp_path / "b")])
    assert res.exit_code == 0, res.output


def test_verify_cli_names_the_int16_element(mlp16, tmp_path):
    res = CliRunner().invoke(cli, ["verify", str(_tampered_build(mlp16, tmp_path / "b", 6))])
    assert res.exit_code == 1, res.output
    assert re.search(r"tensor '[^']+' at index \(0, 6\) of vector \d+: firmware -?\d+, reference -?\d+ "
                     r"\(\d+ of 7 int16 values differ\)", res.output), res.output
