"""ONNX export: parity with onnxruntime, NPU-legal op set of seed 000, determinism, CLI codes."""

import hashlib

import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner

from edgevio import export as ex
from edgevio import zoo
from edgevio.cli import cli

BIG = {"seed001_vsvio", "seed003_resnet18", "seed003_mobilenetv3", "seed003_mobilenetv3_large"}
SMALL = [n for n in zoo.names() if n not in BIG]

# What the seed-000 deployment graph may hold and what it must not (DESIGN/REFERENCE 1).
FORBIDDEN = {"LayerNormalization", "Softmax", "Div", "Sqrt", "BatchNormalization", "ReduceL2",
             "Pow", "Gather", "Slice", "Identity", "LSTM", "GRU", "Einsum"}


def _export(name, tmp_path, **kw):
    out = tmp_path / f"{name}.onnx"
    report = ex.export(name, out, **kw)
    return report, onnx.load(out)


@pytest.mark.parametrize("name", SMALL)
def test_small_models_export_with_parity(name, tmp_path):
    report, proto = _export(name, tmp_path)
    assert report["max_abs_diff"] <= 1e-4
    assert report["params"] == zoo.describe(name)["params"]
    assert proto.opset_import[0].version >= 17
    assert [i.name for i in proto.graph.input] == list(zoo.entry(name).builder.input_names)
    for value in list(proto.graph.input) + list(proto.graph.output):
        dims = [d.dim_value for d in value.type.tensor_type.shape.dim]
        assert all(d > 0 for d in dims), f"{value.name} has a dynamic dimension"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BIG))
def test_paper_size_models_export_with_parity(name, tmp_path):
    report, _ = _export(name, tmp_path)
    assert report["max_abs_diff"] <= 1e-4


@pytest.mark.parametrize("name", ["seed000_csa_mcu", "seed000_csa"])
def test_seed000_deployment_graph_holds_only_npu_ops(name, tmp_path):
    report, proto = _export(name, tmp_path)
    ops = {n.op_type for n in proto.graph.node}
    assert ops <= ex.NPU_OPS and not ops & FORBIDDEN, ops
    expected = {"Transpose", "Conv", "Add", "Mul", "Sigmoid", "MaxPool", "Flatten", "Gemm", "Relu"}
    assert expected <= ops
    assert report["non_npu_nodes"] == []
    consts = {i.name for i in proto.graph.initializer}
    assert all(n.input[1] in consts for n in proto.graph.node if n.op_type in ("Gemm", "MatMul"))
    inferred = onnx.shape_inference.infer_shapes(proto)
    for v in list(inferred.graph.value_info) + list(inferred.graph.output):
        assert len(v.type.tensor_type.shape.dim) <= 4, v.name
    assert [o.name for o in proto.graph.output] == ["pose"] and [i.name for i in proto.graph.input] == ["window"]


def test_softmax_variant_is_flagged_as_not_npu_legal(tmp_path):
    report, proto = _export("seed000_softmax_mcu", tmp_path)
    assert "Softmax" in report["op_types"]
    assert any("two runtime tensors" in n for n in report["non_npu_nodes"])


def test_postprocess_is_left_out_unless_asked(tmp_path):
    base, p0 = _export("seed000_csa_mcu", tmp_path)
    out = tmp_path / "pp.onnx"
    pp = ex.export("seed000_csa_mcu", out, with_postprocess=True)
    p1 = onnx.load(out)
    assert "Div" in pp["op_types"] and "Div" not in base["op_types"]
    meta = {m.key: m.value for m in p1.metadata_props}
    assert meta["edgevio.postprocess"] == "included" and meta["edgevio.quaternion_order"] == "xyzw"
    import onnxruntime as ort

    x = np.random.default_rng(1).standard_normal((1, 50, 17)).astype(np.float32)
    q = ort.InferenceSession(str(out)).run(None, {"window": x})[0][0, 3:]
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-5)
    raw = ort.InferenceSession(str(tmp_path / "seed000_csa_mcu.onnx")).run(None, {"window": x})[0][0]
    from edgevio.zoo.postprocess import normalize_pose_np

    assert np.allclose(normalize_pose_np(raw)[3:], q, atol=1e-5)


def test_export_is_byte_deterministic(tmp_path):
    a, b = tmp_path / "a.onnx", tmp_path / "b.onnx"
    ex.export("seed000_csa_mcu", a)
    ex.export("seed000_csa_mcu", b)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()


def test_batchnorm_with_real_statistics_is_folded_exactly(tmp_path):
    loaded = ex.load("seed000_csa_mcu")
    model = loaded.model.train()
    with torch.no_grad():
        for _ in range(5):  # move the running statistics away from (0, 1)
            model(torch.randn(16, 50, 17) * 3 + 1)
    model.eval()
    data, module = ex.to_onnx(loaded)
    ops = {n.op_type for n in onnx.load_from_string(data).graph.node}
    assert "BatchNormalization" not in ops
    feeds = ex.example_inputs(model)
    with torch.no_grad():
        ref = model.forward_raw(torch.from_numpy(feeds["window"])).numpy()
    import onnxruntime as ort

    got = ort.InferenceSession(data).run(None, feeds)[0]
    assert np.abs(got - ref).max() <= 1e-4


def test_cli_export_success_and_json(tmp_path):
    out, js = tmp_path / "m.onnx", tmp_path / "r.json"
    r = CliRunner().invoke(cli, ["export", "seed000_csa_mcu", "-o", str(out), "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "NPU ops only: yes" in r.output and "parity" in r.output
    assert out.is_file() and js.is_file()


@pytest.mark.parametrize("args,needle", [
    (["export", "nope", "-o", "{tmp}/x.onnx"], "unknown zoo model"),
    (["export", "{tmp}/garbage.pt", "-o", "{tmp}/x.onnx"], "not a readable torch file"),
    (["export", "{tmp}/missing.pt", "-o", "{tmp}/x.onnx"], "does not exist"),
    (["export", "seed000_csa_mcu", "--opset", "13", "-o", "{tmp}/x.onnx"], "opset"),
    (["export", "seed000_csa_mcu", "-o", "{tmp}/no/such/dir/x.onnx"], "does not exist"),
])
def test_cli_export_bad_input_exits_2_with_one_sentence(tmp_path, args, needle):
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output
    assert not (tmp_path / "x.onnx").exists()


def test_cli_export_parity_failure_exits_1_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(ex, "run_parity", lambda *a, **k: 0.5)
    out = tmp_path / "m.onnx"
    r = CliRunner().invoke(cli, ["export", "seed000_csa_mcu", "-o", str(out)])
    assert r.exit_code == 1 and "differs from PyTorch" in r.output
    assert not out.exists()
