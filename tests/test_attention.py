"""Attention as torch exports it (issue 11): each block through rewrite -> quantize -> check
-> compile -> verify; the integer LayerNorm against float and onnxruntime; the rules torch's
exports need, each float-equivalent in onnxruntime; refusals that name the rule."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from bench import attention_bench as ab
from edgevio import fileio
from edgevio.graph.rewrite import RULES, dynamic_matmuls, equivalence, rewrite

pytest.importorskip("torch")


def _through(name, tmp_path, target="host", sim="host", vectors=12):
    """rewrite, quantize, check on the N6 profile, compile, verify: (check report, verify report)."""
    from edgevio.check import check
    from edgevio.codegen import targets
    from edgevio.commands.compile import compile_model
    from edgevio.graph.rewrite import rewrite_file
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize
    from edgevio.verify import verify_build

    f, rw, q = tmp_path / "f.onnx", tmp_path / "rw.onnx", tmp_path / "q.onnx"
    shape = ab.export_block(name, f)
    fileio.write_npz(tmp_path / "cal.npz", ab.data(shape, 32, 0))
    report = rewrite_file(f, rw)  # raises CheckFailed if onnxruntime sees a difference
    assert report["max_relative_diff"] < 1e-5
    new = onnx.load(str(rw))
    assert dynamic_matmuls(new) == [] and not [n for n in new.graph.node if n.op_type == "Gather"]
    assert all(len(vi.type.tensor_type.shape.dim) <= 4 for vi in onnx.shape_inference.infer_shapes(new).graph.value_info)
    quantize(rw, tmp_path / "cal.npz", q, sqnr=False)
    chk = check(lower_qdq(q), targets.load("stm32n6-npu"))  # lower_qdq is not partial: every node lowers
    compile_model(q, target, tmp_path / "build", n_vectors=vectors)
    return chk, verify_build(tmp_path / "build", sim=sim)


@pytest.mark.parametrize("name", ab.BLOCKS)
def test_block_lowers_and_runs_bit_exact_on_the_host(name, tmp_path):
    from edgevio.check import WIDE_REASON

    chk, v = _through(name, tmp_path)
    # every MAC on the NPU but those of the int16 output head (quantize --output-bits 16),
    # which is the CPU's by definition
    assert chk["summary"]["unlowered_steps"] == 0
    assert all(s["unit"] == "npu" for s in chk["steps"] if s["macs"] and s["reasons"] != [WIDE_REASON])
    on_cpu = [s["op"] for s in chk["steps"] if s["unit"] == "cpu" and s["reasons"] != [WIDE_REASON]]
    # ST runs these in software; the q, k, v slices became projections (slice-to-projection),
    # and the one slice left is the ViT head's read of its class token
    assert set(on_cpu) <= {"softmax", "layernorm", "lut", "slice"}, on_cpu
    assert on_cpu.count("slice") == (name == "vit_class_token")
    assert v["bytes_differing"] == 0 and v["bytes_compared"] > 0


@pytest.mark.slow
@pytest.mark.arm
@pytest.mark.qemu
@pytest.mark.parametrize("name", ab.BLOCKS)
def test_block_runs_bit_exact_in_qemu(name, tmp_path):
    _, v = _through(name, tmp_path, target="stm32n6-npu", sim="qemu", vectors=4)
    assert v["bytes_differing"] == 0 and v["bytes_compared"] > 0


def test_in_projection_is_an_npu_pointwise_conv(tmp_path):
    """The (50, 1, 32) x (32, 96) product of nn.TransformerEncoderLayer: 50 positions, not a batch."""
    from edgevio.check import check
    from edgevio.codegen import targets
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize

    f = tmp_path / "f.onnx"
    shape = ab.export_block("encoder_post_norm_relu", f)
    fileio.write_npz(tmp_path / "cal.npz", ab.data(shape, 16, 0))
    quantize(f, tmp_path / "cal.npz", tmp_path / "q.onnx", sqnr=False)
    prog = lower_qdq(tmp_path / "q.onnx", partial=True)
    steps = {s["step"]: s for s in check(prog, targets.load("stm32n6-npu"))["steps"]}
    proj = steps["/enc/self_attn/MatMul"]
    assert proj["op"] == "fc" and proj["unit"] == "npu", proj
    assert prog.tensors[next(s for s in prog.steps if s.name == "/enc/self_attn/MatMul").inputs[0]].shape[0] == 50


def test_a_real_batch_is_still_refused():
    from edgevio.check import check
    from edgevio.codegen import targets
    from edgevio.codegen.testmodels import mlp

    prog = mlp()
    for t in prog.tensors.values():
        if t.kind != "const":
            t.shape = (2,) + tuple(t.shape[1:])
    fcs = [s for s in check(prog, targets.load("stm32n6-npu"))["steps"] if s["op"] == "fc"]
    assert fcs and all(s["unit"] == "cpu" and "batch 2" in s["reasons"][0] for s in fcs)


# ---- LayerNorm ------------------------------------------------------------------------------
def test_integer_layernorm_matches_float_and_onnxruntime_qdq(tmp_path):
    row = ab.layernorm_row(tmp_path, n_calib=64, n_held=100)
    assert row["sqnr_db"] > 27 and row["sqnr_db"] >= row["ort_qdq_sqnr_db"] - 0.5, row
    assert row["max_steps_from_float_between"] <= 1 and row["share_equal"] > 0.99, row


@pytest.mark.parametrize("rounding", ["double", "single"])
def test_layernorm_kernel_bit_exact_under_sanitizers(tmp_path, rounding):
    from edgevio.codegen import testmodels
    from edgevio.commands.compile import compile_model
    from edgevio.verify import verify_build

    (tmp_path / "prog").mkdir()
    testmodels.norms(0, rounding).save(tmp_path / "prog")
    compile_model(tmp_path / "prog", "host", tmp_path / "build", n_vectors=60)
    r = verify_build(tmp_path / "build", sim="host", sanitize=True)
    assert r["bytes_differing"] == 0 and r["bytes_compared"] == 60 * (3 + 165 + 1400 + 132), r.get("first_mismatch")


def test_layernorm_reference_kernel_against_float():
    """The integer kernel normalizes: outputs within a step or two of the float formula on the
    same int8 input, a constant row gives beta, and the result ignores the input's scale."""
    from edgevio.refint import kernels as K
    from edgevio.refint.arith import quantize_multiplier

    rng = np.random.default_rng(0)
    c, s_x, s_y, zp = 48, 0.05, 0.02, 3
    gamma, beta = rng.uniform(0.5, 1.5, c), rng.uniform(-0.5, 0.5, c)
    frac = 15 - ((c - 1).bit_length() + 1) // 2
    s_g = max(gamma.max() / (2 ** 14 - 1), beta.max() * 2 ** frac / 2 ** 29)
    m, sh = quantize_multiplier(s_g * 2.0 ** -frac / s_y)
    p = {"x_zp": zp, "y_zp": -5, "eps": round(1e-5 * c * c / s_x ** 2), "frac_bits": frac, "y_mult": m, "y_shift": sh}
    g, b = np.rint(gamma / s_g).astype(np.int32), np.rint(beta * 2 ** frac / s_g).astype(np.int32)
    x = rng.integers(-128, 128, size=(64, c)).astype(np.int8)
    x[0] = 17  # a constant row
    y = K.layernorm(x, g, b, p, "single").astype(np.int64)
    real = (x.astype(np.float64) - zp) * s_x
    norm = (real - real.mean(1, keepdims=True)) / np.sqrt(real.var(1, keepdims=True) + 1e-5)
    want = np.clip(np.rint((norm * gamma + beta) / s_y) - 5, -128, 127)
    assert np.abs(y - want).max() <= 1
    assert np.array_equal(y[0], np.clip(np.rint(beta / s_y) - 5, -128, 127))


# ---- the rules torch's exports need ---------------------------------------------------------
def _model(nodes, inputs, inits=(), opset=17):
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
                              [numpy_helper.from_array(np.asarray(v), k) for k, v in inits])
    return onnx.shape_inference.infer_shapes(helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)]))


@pytest.mark.parametrize("half_first", [False, True])
def test_erf_gelu_becomes_one_gelu(half_first):
    nodes = [helper.make_node("Div", ["x", "r2"], ["d"]), helper.make_node("Erf", ["d"], ["e"]),
             helper.make_node("Add", ["e", "one"], ["a"])]
    if half_first:
        nodes += [helper.make_node("Mul", ["x", "half"], ["h"]), helper.make_node("Mul", ["h", "a"], ["y"])]
    else:
        nodes += [helper.make_node("Mul", ["x", "a"], ["m"]), helper.make_node("Mul", ["m", "half"], ["y"])]
    model = _model(nodes, [("x", [1, 5, 8])], [("r2", np.float32(np.sqrt(2))), ("one", np.float32(1)),
                                               ("half", np.float32(0.5))])
    new, changes = rewrite(model)
    assert [n.op_type for n in new.graph.node] == ["Gelu"]
    assert any(c.rule == "erf-to-gelu" and c.applied for c in changes)
    assert equivalence(model, new)["y"]["relative"] < 1e-6


def test_five_d_transpose_between_reshapes_becomes_4d():
    """Unsqueeze -> 5-D Transpose -> Squeeze -> Gather (nn.MultiheadAttention's q, k, v split)."""
    nodes = [helper.make_node("Reshape", ["x", "s1"], ["r"]), helper.make_node("Unsqueeze", ["r", "ax0"], ["u"]),
             helper.make_node("Transpose", ["u"], ["t"], perm=[3, 1, 2, 0, 4]),
             helper.make_node("Squeeze", ["t", "axm2"], ["sq"]),
             helper.make_node("Gather", ["sq", "i1"], ["y"], axis=0)]
    model = _model(nodes, [("x", [6, 1, 12])], [("s1", np.array([6, 1, 3, 4], np.int64)), ("ax0", np.array([0], np.int64)),
                                                ("axm2", np.array([-2], np.int64)), ("i1", np.array(1, np.int64))])
    new, changes = rewrite(model)
    applied = {c.rule for c in changes if c.applied}
    assert {"transpose-to-4d", "fold-reshapes", "gather-to-slice"} <= applied
    shapes = onnx.shape_inference.infer_shapes(new).graph.value_info
    assert all(len(vi.type.tensor_type.shape.dim) <= 4 for vi in shapes)
    assert not {"Gather", "Unsqueeze"} & {n.op_type for n in new.graph.node}
    assert equivalence(model, new)["y"]["relative"] == 0.0


def test_one_pass_reaches_the_fixed_point(tmp_path):
    f = tmp_path / "f.onnx"
    ab.export_block("encoder_post_norm_relu", f)
    once, _ = rewrite(onnx.load(str(f)))
    twice, changes = rewrite(once)
    assert [c for c in changes if c.applied] == [] and len(twice.graph.node) == len(once.graph.node)


def test_causal_mask_gets_a_finite_value_and_a_whole_masked_row_is_skipped():
    mask = np.triu(np.full((4, 4), -np.inf, np.float32), 1)
    nodes = [helper.make_node("Add", ["x", "m"], ["s"]), helper.make_node("Softmax", ["s"], ["y"], axis=-1)]
    model = _model(nodes, [("x", [1, 2, 4, 4])], [("m", mask)])
    new, changes = rewrite(model)
    assert [c.rule for c in changes if c.applied] == ["finite-mask"]
    assert all(np.isfinite(numpy_helper.to_array(i)).all() for i in new.graph.initializer)
    assert equivalence(model, new)["y"]["relative"] == 0.0
    mask[2] = -np.inf
    new, changes = rewrite(_model(nodes, [("x", [1, 2, 4, 4])], [("m", mask)]))
    assert [c.applied for c in changes] == [False] and "masked whole" in changes[0].detail


def test_every_refusal_of_an_op_a_rule_lowers_names_the_rule():
    from edgevio.graph.rewrite import LOWERED_BY
    from edgevio.quant.qdq import why_not_quantizable

    assert set(LOWERED_BY.values()) <= set(RULES)
    for op in ("LSTM", "GRU", "Gather", "Erf"):
        why = why_not_quantizable(helper.make_node(op, ["a", "b"], ["c"]), {}, {})
        assert f"rule {LOWERED_BY[op]}" in why, why
    dyn = why_not_quantizable(helper.make_node("MatMul", ["a", "b"], ["c"]), {}, {})
    assert "matmul-to-mul-conv" in dyn


def test_compile_refusal_of_an_lstm_names_the_rule(tmp_path):
    from test_rewrite import _lstm_model

    from edgevio.errors import UserError
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize

    onnx.save(_lstm_model(), str(tmp_path / "f.onnx"))
    fileio.write_npz(tmp_path / "cal.npz", {"x": np.random.default_rng(0).standard_normal((8, 5, 3)).astype(np.float32)})
    quantize(tmp_path / "f.onnx", tmp_path / "cal.npz", tmp_path / "q.onnx", sqnr=False)
    with pytest.raises(UserError, match="rule lstm-unroll"):
        lower_qdq(tmp_path / "q.onnx")


def test_tanh_gelu_becomes_one_gelu_table_and_a_plain_tanh_keeps_its_opset(tmp_path):
    import io
    import warnings

    import torch

    from edgevio.quant.quantize import quantize

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(torch.nn.Sequential(torch.nn.Linear(8, 8), torch.nn.GELU(approximate="tanh")),
                          torch.randn(1, 8), buf, dynamo=False, opset_version=17, input_names=["x"], output_names=["y"])
    model = onnx.load_from_string(buf.getvalue())
    new, changes = rewrite(model)
    assert [n.op_type for n in new.graph.node if n.op_type not in ("MatMul", "Add", "Gemm")] == ["Gelu"]
    assert any(c.rule == "tanh-to-gelu" and c.applied for c in changes)
    assert equivalence(model, new)["y"]["relative"] < 1e-6
    onnx.save(new, str(tmp_path / "rw.onnx"))
    fileio.write_npz(tmp_path / "cal.npz", {"x": np.random.default_rng(0).standard_normal((64, 8)).astype(np.float32)})
    report = quantize(tmp_path / "rw.onnx", tmp_path / "cal.npz", tmp_path / "q.onnx")
    assert report["output_sqnr_db"]["y"] > 30 and report["float_nodes"] == []
    plain = _model([helper.make_node("Tanh", ["x"], ["y"])], [("x", [1, 4])])
    new, changes = rewrite(plain)
    assert changes == [] and new.opset_import[0].version == 17
