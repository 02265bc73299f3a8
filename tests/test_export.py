"""ONNX export: parity with onnxruntime, NPU-legal op set of seed 000, determinism, CLI codes."""

import hashlib
import json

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
    # the MCU variant is residual: its deployed graph outputs the increment, the host composes
    out_name = "pose_increment" if name == "seed000_csa_mcu" else "pose"
    assert [o.name for o in proto.graph.output] == [out_name] and [i.name for i in proto.graph.input] == ["window"]
    meta = {m.key: m.value for m in proto.metadata_props}
    assert meta["edgevio.output_kind"] == out_name and (("edgevio.compose" in meta) == (name == "seed000_csa_mcu"))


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
    assert meta["edgevio.output_kind"] == "pose" and "edgevio.compose" not in meta  # the whole pose in the graph
    out = ort.InferenceSession(str(tmp_path / "seed000_csa_mcu.onnx")).run(None, {"window": x})[0][0]
    from edgevio.zoo.postprocess import compose_pose_np, normalize_pose_np

    prev = x[0, :, -7:].mean(0)  # the zoo model's scaler is the identity; the graph averages the rows
    assert np.allclose(normalize_pose_np(compose_pose_np(prev, out, "body"))[3:], q, atol=1e-5)


def _trained_like(mode="body", seed=0):
    """A seed-000 MCU model with a non-trivial scaler and non-zero rotation correction."""
    model = zoo.get("seed000_csa_mcu", residual_pose=mode).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    mean = torch.randn(17, generator=gen, dtype=torch.float64)
    scale = torch.rand(17, generator=gen, dtype=torch.float64) + 0.5
    model.set_input_scaler(mean, scale)
    return model, mean, scale


def _windows(n, mean, scale, seed=0):
    """Random raw windows with the previous pose repeated on every row, and their scaled form."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 50, 17, generator=gen, dtype=torch.float64)
    x[:, :, 7:10] += torch.tensor([0.0, 0.0, 9.81], dtype=torch.float64)
    prev = torch.cat([10 * torch.randn(n, 3, generator=gen, dtype=torch.float64),
                      torch.nn.functional.normalize(torch.randn(n, 4, generator=gen, dtype=torch.float64), dim=1)], 1)
    x[:, :, -7:] = prev[:, None]
    return prev.numpy(), ((x - mean) / scale).float()


@pytest.mark.parametrize("mode", ["body", "world"])
def test_increment_graph_plus_host_compose_is_the_torch_forward(mode):
    """Deployed graph (onnxruntime) -> pose increment; host compose with the previous pose == forward."""
    import onnxruntime as ort

    from edgevio.zoo.postprocess import composer_from_metadata, normalize_pose_np

    model, mean, scale = _trained_like(mode)
    data, _ = ex.to_onnx(ex.LoadedModel(model, "seed000_csa_mcu", {"residual_pose": mode}, "test"))
    proto = onnx.load_from_string(data)
    meta = {m.key: m.value for m in proto.metadata_props}
    assert meta["edgevio.output_kind"] == "pose_increment"
    assert json.loads(meta["edgevio.compose"])["mode"] == mode
    assert [o.name for o in proto.graph.output] == ["pose_increment"]
    assert ex.non_npu_nodes(proto) == []
    compose = composer_from_metadata(meta)
    prev, x = _windows(16, mean, scale)
    sess = ort.InferenceSession(data)
    inc = np.concatenate([sess.run(None, {"window": x[i:i + 1].numpy()})[0] for i in range(len(x))])
    with torch.no_grad():
        raw, pose, inc_t = model.forward_raw(x).numpy(), model(x).numpy(), model.forward_increment(x).numpy()
    assert np.abs(inc - inc_t).max() <= 1e-5
    got = compose(prev, inc)
    assert np.abs(got - raw).max() <= 1e-4
    assert np.abs(normalize_pose_np(got) - pose).max() <= 1e-4
    # the increment is small next to the pose it moves: what its int8 scale is sized by
    assert np.abs(inc).max() < 0.2 * np.abs(raw).max()


def test_absolute_pose_models_declare_no_increment(tmp_path):
    from edgevio.zoo.postprocess import composer_from_metadata

    report, proto = _export("seed000_csa", tmp_path)
    meta = {m.key: m.value for m in proto.metadata_props}
    assert report["output_kind"] == "pose" and composer_from_metadata(meta) is None
    report, proto = _export("seed004_io_lstm", tmp_path)
    assert report["output_kind"] == "pose"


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
        ref = model.forward_increment(torch.from_numpy(feeds["window"])).numpy()  # the deployed part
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


def test_int8_rollout_of_the_increment_graph_tracks_the_float_one(tmp_path):
    """Quantized (int8 reference interpreter) + host compose: the attitude keeps moving with the
    float rollout instead of stalling on the LSB of an absolute-pose output."""
    import onnxruntime as ort

    from edgevio import fileio
    from edgevio.data.windows import StandardScaler, seed000_dataset
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize
    from edgevio.refint.interpreter import dequantize_outputs, quantize_inputs, run_program
    from edgevio.train.evaluate import rollout_with
    from edgevio.zoo.postprocess import onnx_composer

    d = seed000_dataset(1, seed=3, duration_s=5.0)
    model = zoo.get("seed000_csa_mcu").eval()
    torch.nn.init.zeros_(model.pos_out.weight)  # the physics prior: gyro + tilt, a constant step
    with torch.no_grad():
        model.pos_out.bias.copy_(torch.tensor([0.02, -0.01, 0.0]))
    scaler = StandardScaler().fit(d["inputs"])
    model.set_input_scaler(scaler.mean, scaler.scale)
    loaded = ex.LoadedModel(model, "seed000_csa_mcu", {}, "test",
                            {"mean": scaler.mean.tolist(), "scale": scaler.scale.tolist()})
    data, _ = ex.to_onnx(loaded)
    f32 = tmp_path / "m.onnx"
    f32.write_bytes(data)
    fileio.write_npz(tmp_path / "calib.npz", {"window": scaler.transform(d["inputs"]).astype(np.float32)})
    rep = quantize(f32, tmp_path / "calib.npz", tmp_path / "m.q.onnx", sqnr=False)
    assert rep["tensors"]["pose_increment"]["scale"] < 1e-3  # vs ~0.1 for an absolute-pose output
    prog = lower_qdq(tmp_path / "m.q.onnx")
    sess = ort.InferenceSession(data)
    compose = onnx_composer(f32)
    assert compose is not None

    def int8(x):
        return dequantize_outputs(prog, run_program(prog, quantize_inputs(prog, {"window": x})))["pose_increment"]

    def flt(x):
        return sess.run(None, {"window": x})[0]

    ids = d["sequence_ids"]
    est = {k: rollout_with(f, d["inputs"], ids, scaler.mean, scaler.scale, compose) for k, f in (("int8", int8), ("float", flt))}

    def angle_deg(a, b):
        return np.degrees(2 * np.arccos(np.abs((a[:, 3:] * b[:, 3:]).sum(-1)).clip(max=1.0)))

    truth = d["targets"].astype(np.float64)
    turned = angle_deg(truth[:1].repeat(len(truth), 0), truth).max()
    assert turned > 10.0  # the sequence turns: a stalled rollout would be far off
    assert angle_deg(est["float"], truth).max() < 3.0
    assert angle_deg(est["int8"], est["float"]).max() < 1.0
    steps = np.linalg.norm(np.diff(est["int8"][:, :3], axis=0), axis=1)
    assert np.allclose(steps, np.linalg.norm([0.02, -0.01, 0.0]), atol=2e-3)  # 2 cm steps are not rounded away


def test_parity_session_runs_on_one_thread_that_does_not_spin(monkeypatch):
    """The parity check's onnxruntime session: one intra-op thread, no spin-waiting (the
    default pool spins a thread per core), and the same difference a default session gives."""
    import onnxruntime as ort

    loaded = ex.load("seed000_csa_mcu")
    data, module = ex.to_onnx(loaded)
    feeds = ex.example_inputs(loaded.model)
    seen = []
    real = ort.InferenceSession

    def recording(model, options=None, **kw):
        seen.append(options)
        return real(model, options, **kw)

    monkeypatch.setattr(ort, "InferenceSession", recording)
    diff = ex.run_parity(data, module, feeds)
    (so,) = seen
    assert so.intra_op_num_threads == 1 and so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    default = real(data, providers=["CPUExecutionProvider"]).run(None, feeds)
    with torch.no_grad():
        ref = module(*[torch.from_numpy(v) for v in feeds.values()])
    ref = ref if isinstance(ref, (tuple, list)) else (ref,)
    assert diff == max(float(np.max(np.abs(r.numpy().astype(np.float64) - o.astype(np.float64))))
                       for r, o in zip(ref, default))
