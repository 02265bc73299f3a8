"""Issue 13's methods: cross-layer equalization keeps the float function, bias correction and
AdaRound keep only what held-back samples confirm, and every method's QDQ model stays valid
for onnxruntime and lowers to a program the reference interpreter runs within 1 LSB of it."""

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgevio import fileio, testmodels
from edgevio.lower.from_qdq import lower_qdq
from edgevio.quant import equalize
from edgevio.quant.prepare import prepare
from edgevio.quant.quantize import quantize
from edgevio.refint.interpreter import quantize_inputs, run_program
from helpers import agreement, ort_run, requantize_float, run_cli


@pytest.fixture(scope="module")
def conv1d(tmp_path_factory):
    root = tmp_path_factory.mktemp("methods")
    f, c = root / "conv1d.onnx", root / "conv1d.calib.npz"
    testmodels.export("conv1d", f)
    fileio.write_npz(c, testmodels.calibration("conv1d", 160))
    return root, f, c


def _pair_model(act: str) -> onnx.ModelProto:
    """Gemm -> act -> Gemm with channels of very different ranges."""
    rng = np.random.default_rng(0)
    w1 = (rng.standard_normal((8, 6)) * np.array([0.05, 0.1, 1, 2, 4, 8])).astype(np.float32)
    w2 = rng.standard_normal((6, 3)).astype(np.float32)
    nodes = [helper.make_node("Gemm", ["x", "w1", "b1"], ["h"], name="g1")]
    if act == "Relu":
        nodes.append(helper.make_node("Relu", ["h"], ["a"], name="act"))
    else:
        nodes.append(helper.make_node("Clip", ["h", "lo", "hi"], ["a"], name="act"))
    nodes.append(helper.make_node("Gemm", ["a", "w2"], ["y"], name="g2"))
    inits = [numpy_helper.from_array(w1, "w1"), numpy_helper.from_array(np.full(6, 0.1, np.float32), "b1"),
             numpy_helper.from_array(w2, "w2"), numpy_helper.from_array(np.array(0, np.float32), "lo"),
             numpy_helper.from_array(np.array(6, np.float32), "hi")]
    g = helper.make_graph(nodes, "pair", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_equalization_keeps_the_float_function_and_evens_channel_ranges():
    model, _ = prepare(_pair_model("Relu"))
    calib = {"x": np.random.default_rng(1).standard_normal((200, 8)).astype(np.float32)}
    eq, recs = equalize.equalize(model, calib)
    assert len(recs) == 1 and recs[0]["rescaled"]
    assert recs[0]["channel_range_ratio_after"] < recs[0]["channel_range_ratio_before"]
    assert recs[0]["predicted_noise_db"] < 0
    before, after = ort_run(model, calib)["y"], ort_run(eq, calib)["y"]
    assert np.abs(before - after).max() <= 1e-4 * np.abs(before).max()
    w1 = {i.name: numpy_helper.to_array(i) for i in eq.graph.initializer}["w1"]
    assert not np.allclose(w1, {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}["w1"])


def test_relu6_ends_no_pair():
    model, _ = prepare(_pair_model("Clip"))
    consts = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    assert equalize.find_pairs(model, consts) == []


def test_equalization_check_catches_a_changed_function(monkeypatch):
    model, _ = prepare(_pair_model("Relu"))
    calib = {"x": np.random.default_rng(1).standard_normal((50, 8)).astype(np.float32)}
    real = equalize._scale_along
    calls = []

    def broken(w, axis, s):  # forget the second layer's inverse scale
        calls.append(axis)
        return real(w, axis, s) if len(calls) == 1 else w
    monkeypatch.setattr(equalize, "_scale_along", broken)
    with pytest.raises(RuntimeError, match="changed the float output"):
        equalize.equalize(model, calib)


def _lowered_agrees(qpath, name="conv1d"):
    prog = lower_qdq(qpath)
    held = testmodels.calibration(name, 60, seed=7)
    ref = run_program(prog, quantize_inputs(prog, held))
    ort_out = ort_run(qpath, held)
    for fname, qname in prog.float_outputs.items():
        expect = requantize_float(prog, qname, ort_out[fname]).reshape(ref[qname].shape)
        worst, same = agreement(ref[qname], expect)
        assert worst <= 1 and same >= 0.98, f"{fname}: max diff {worst} LSB, {same:.2%} identical"


@pytest.mark.parametrize("opts", [{"equalization": "on", "bias_correction": "on", "adaround_iters": 30},
                                  {"equalization": "auto", "bias_correction": "auto"}])
def test_methods_keep_qdq_valid_and_lowerable(conv1d, opts):
    root, f, c = conv1d
    q = root / f"m{len(opts)}.q.onnx"
    rep = quantize(f, c, q, **opts)
    onnx.checker.check_model(onnx.load(str(q)))
    steps = rep["steps"]
    if opts.get("adaround_iters"):
        assert steps["adaround"]["layers"] and steps["adaround"]["seconds"] >= 0
        for rec in steps["adaround"]["layers"].values():
            # kept only when better on samples the fit never saw
            assert rec["sqnr_after_db"] >= rec["sqnr_before_db"]
            assert rec["kept"] == (rec["learned_sqnr_db"] > rec["sqnr_before_db"])
    if "bias_correction" in steps:
        for rec in steps["bias_correction"]["layers"].values():
            if "sqnr_before_db" in rec:
                assert rec["sqnr_after_db"] >= rec["sqnr_before_db"]
    if opts["equalization"] == "auto":
        trials = steps["selection"]["trials"]
        best = max(t["heldback_sqnr_db"] for t in trials)
        chosen = steps["selection"]["chosen"]
        assert any(t["heldback_sqnr_db"] == best and all(t[k] == v for k, v in chosen.items()) for t in trials)
    _lowered_agrees(q)


def test_adaround_levels_are_int8_with_the_nearest_rounding_scale(conv1d):
    root, f, c = conv1d
    q = root / "ada.q.onnx"
    rep = quantize(f, c, q, equalization="off", bias_correction="off", adaround_iters=40, sqnr=False)
    plain = root / "plain.q.onnx"
    quantize(f, c, plain, equalization="off", bias_correction="off", sqnr=False)
    a = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(q)).graph.initializer}
    b = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(plain)).graph.initializer}
    assert a.keys() == b.keys()
    flipped = 0
    for k, v in a.items():
        if k.endswith("_quantized") and v.dtype == np.int8:  # weights (biases are int32)
            assert v.min() >= -127 and v.max() <= 127
            assert np.abs(v.astype(int) - b[k].astype(int)).max() <= 1  # up or down, never further
            flipped += int((v != b[k]).sum())
        if k.endswith("_scale"):
            assert np.array_equal(v, b[k])
    kept = sum(r["flipped"] for r in rep["steps"]["adaround"]["layers"].values())
    assert flipped == kept


def test_cli_rejects_a_bad_choice(conv1d, tmp_path):
    _, f, c = conv1d
    code, out = run_cli("quantize", str(f), "--calib", str(c), "-o", str(tmp_path / "x.onnx"), "--equalization", "maybe")
    assert code == 2 and "maybe" in out
    code, out = run_cli("quantize", str(f), "--calib", str(c), "-o", str(tmp_path / "x.onnx"), "--adaround-iters", "-1")
    assert code == 2


@pytest.mark.slow
def test_every_method_compiles_and_verifies_bit_exact(conv1d, tmp_path):
    from edgevio.commands.compile import compile_model
    from edgevio.verify import verify_build

    root, f, c = conv1d
    q = tmp_path / "all.q.onnx"
    quantize(f, c, q, equalization="on", bias_correction="on", adaround_iters=30, sqnr=False)
    out = compile_model(q, "cortex-m55", tmp_path / "build", n_vectors=100, seed=1)["out"]
    r = verify_build(out, sim="host")
    assert r["vectors"] == 100 and r["bytes_compared"] > 0
    assert r["bytes_differing"] == 0, r["first_mismatch"]


def _stats(x):
    from edgevio.quant import calibrate

    s = calibrate.TensorStats()
    s.update_minmax(x)
    s.start_histogram(calibrate.PERCENTILE_BINS)
    s.update_histogram(x)
    return s


def test_auto_range_is_judged_on_held_back_values():
    from edgevio.quant import calibrate

    rng = np.random.default_rng(0)
    fit = rng.standard_normal(20000)
    val = rng.standard_normal(5000)
    # one huge outlier seen only in the fit samples: its minmax range wastes the levels
    chosen = calibrate.choose_methods({"t": _stats(np.append(fit, 60.0))}, {"t": _stats(val)}, 99.99)
    assert chosen["t"] != "minmax"
    # a bounded uniform tensor: clipping any of it costs, minmax is the least error
    u = rng.uniform(-1, 1, 20000)
    chosen = calibrate.choose_methods({"t": _stats(u)}, {"t": _stats(rng.uniform(-1, 1, 5000))}, 99.99)
    errs = {m: calibrate.heldback_error(_stats(rng.uniform(-1, 1, 5000)), *calibrate.range_for(_stats(u), m, 99.99))
            for m in calibrate.RANGE_METHODS}
    assert errs[chosen["t"]] <= 1.05 * min(errs.values())


def test_method_auto_names_each_tensors_method(conv1d):
    root, f, c = conv1d
    rep = quantize(f, c, root / "auto.q.onnx", method="auto", equalization="off", bias_correction="off")
    methods = {t["range_method"] for t in rep["tensors"].values() if "range_method" in t}
    assert methods and methods <= {"minmax", "percentile", "entropy", "mse"}
    assert sum(rep["steps"]["range_methods"]["count"].values()) == len([t for t in rep["tensors"].values() if "range_method" in t])
    _lowered_agrees(root / "auto.q.onnx")


def _near_constant_head_model() -> onnx.ModelProto:
    """x -> Gemm (tiny weights, spread biases) -> HardSwish -> Gemm -> y: the hidden tensor
    is nearly its bias, so its per-channel int8 rounding is the same on every sample and
    reaches y as one fixed error through the HardSwish, where neither Gemm's own input and
    weights show it (seed003_mcu's neck and heads)."""
    rng = np.random.default_rng(3)
    w1 = (rng.standard_normal((8, 32)) * 1e-5).astype(np.float32)
    b1 = rng.uniform(0.1, 1.0, 32).astype(np.float32)
    b1[0] = 20.0  # one wide channel: a coarse int8 step for all of them
    w2 = rng.standard_normal((32, 3)).astype(np.float32)
    w2[0] = 0.01
    # outputs near -1, 0.3 and 1: the middle one inside the int8 range, where its error shows
    # (a constant output at the range's edge hides the error in saturation)
    b2 = (np.array([-1.0, 0.3, 1.0]) - (b1 * np.clip(b1 + 3, 0, 6) / 6) @ w2).astype(np.float32)
    nodes = [helper.make_node("Gemm", ["x", "w1", "b1"], ["h"], name="g1"),
             helper.make_node("HardSwish", ["h"], ["a"], name="act"),
             helper.make_node("Gemm", ["a", "w2", "b2"], ["y"], name="g2")]
    inits = [numpy_helper.from_array(v, k) for k, v in (("w1", w1), ("b1", b1), ("w2", w2), ("b2", b2))]
    g = helper.make_graph(nodes, "head", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_bias_correction_removes_the_networks_mean_error_at_the_output(tmp_path):
    f, c = tmp_path / "head.onnx", tmp_path / "head.calib.npz"
    onnx.save(_near_constant_head_model(), str(f))
    fileio.write_npz(c, {"x": np.random.default_rng(0).standard_normal((300, 8)).astype(np.float32)})
    held = {"x": np.random.default_rng(1).standard_normal((200, 8)).astype(np.float32)}
    ref = ort_run(f, held)["y"].astype(np.float64)

    def sqnr(q):
        d = ort_run(q, held)["y"] - ref
        return 10 * np.log10((ref ** 2).sum() / (d ** 2).sum())
    quantize(f, c, tmp_path / "off.q.onnx", bias_correction="off", sqnr=False)
    rep = quantize(f, c, tmp_path / "on.q.onnx", bias_correction="on", sqnr=False)
    rec = rep["steps"]["output_bias_correction"]["layers"]["g2"]
    assert rec["kept"] and rec["sqnr_after_db"] > rec["sqnr_before_db"]
    assert sqnr(tmp_path / "on.q.onnx") > sqnr(tmp_path / "off.q.onnx") + 3
    prog = lower_qdq(tmp_path / "on.q.onnx")
    out = run_program(prog, quantize_inputs(prog, held))
    for fname, qname in prog.float_outputs.items():
        expect = requantize_float(prog, qname, ort_run(tmp_path / "on.q.onnx", held)[fname]).reshape(out[qname].shape)
        assert agreement(out[qname], expect)[0] <= 1


def test_output_heads_reach_through_a_concat():
    from edgevio.quant import biascorr

    model = _near_constant_head_model()
    model.graph.node[2].output[0] = "y1"
    model.graph.node.append(helper.make_node("Concat", ["y1", "a"], ["y"], name="cat", axis=1))
    del model.graph.output[:]
    model.graph.output.append(helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 35]))
    consts = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    carried = {n.name: True for n in model.graph.node}
    axis, parts, nodes = biascorr.output_heads(model, carried, consts)["y"]
    assert axis == 1 and parts == ["y1", "a"] and [n and n.name for n in nodes] == ["g2", None]
