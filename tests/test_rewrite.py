"""Graph rewrites: each rule computes the same function in onnxruntime, and the rewritten
attention model quantizes and lowers to integer steps the NPU profile accepts."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

from edgevio.cli import cli as main
from edgevio.errors import UserError
from edgevio.graph.rewrite import dynamic_matmuls, equivalence, rewrite
from edgevio.onnxutil import static_shapes


def _matmul_model(a_shape, b_shape, const_b: bool = False, pre_transpose: bool = False) -> onnx.ModelProto:
    """x (1, |A|) and y (1, |B|) reshaped to A and B, then MatMul(A, B) -> out."""
    nodes, inits = [], []
    na, nb = int(np.prod(a_shape)), int(np.prod(b_shape))
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, na])]
    inits.append(numpy_helper.from_array(np.array(a_shape, dtype=np.int64), "shape_a"))
    nodes.append(helper.make_node("Reshape", ["x", "shape_a"], ["a"]))
    a = "a"
    if pre_transpose:  # A given as its last-two-axes transpose, as torch exports q^T
        inits[-1] = numpy_helper.from_array(np.array(a_shape[:-2] + (a_shape[-1], a_shape[-2]), dtype=np.int64), "shape_a")
        perm = list(range(len(a_shape) - 2)) + [len(a_shape) - 1, len(a_shape) - 2]
        nodes.append(helper.make_node("Transpose", ["a"], ["a_t"], perm=perm))
        a = "a_t"
    if const_b:
        w = np.random.default_rng(1).standard_normal(b_shape).astype(np.float32)
        inits.append(numpy_helper.from_array(w, "b"))
    else:
        inputs.append(helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, nb]))
        inits.append(numpy_helper.from_array(np.array(b_shape, dtype=np.int64), "shape_b"))
        nodes.append(helper.make_node("Reshape", ["y", "shape_b"], ["b"]))
    nodes.append(helper.make_node("MatMul", [a, "b"], ["out"], name="mm"))
    graph = helper.make_graph(nodes, "g", inputs, [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return onnx.shape_inference.infer_shapes(model)


@pytest.mark.parametrize("a_shape,b_shape", [
    ((5, 3), (3, 7)),              # rank 2, N > M: B is materialized
    ((1, 9, 4), (1, 4, 6)),        # rank 3, N < M: A is materialized
    ((1, 2, 6, 4), (1, 2, 4, 6)),  # multi-head Q K^T
    ((1, 2, 4, 6), (1, 2, 6, 6)),  # multi-head P V
    ((2, 3, 5), (2, 5, 4)),        # heads on the first axis
    ((1, 5), (5, 4)),              # one row: nothing to materialize
    ((4, 5), (5, 1)),              # one column
])
def test_matmul_becomes_mul_and_ones_conv_with_the_same_outputs(a_shape, b_shape):
    model = _matmul_model(a_shape, b_shape)
    new, changes = rewrite(model)
    assert [c.applied for c in changes if c.rule == "matmul-to-mul-conv"] == [True]
    assert dynamic_matmuls(new) == [] and dynamic_matmuls(model) == ["MatMul node 'mm'"]
    ops = [n.op_type for n in new.graph.node]
    assert "Mul" in ops and "Conv" in ops and "MatMul" not in ops
    # the NPU broadcasts one operand only: at most one Mul input differs from its output
    shapes = static_shapes(new)
    for n in new.graph.node:
        if n.op_type == "Mul":
            out = shapes[n.output[0]]
            assert sum(shapes[i] != out for i in n.input) <= 1
    eq = equivalence(model, new)
    assert eq["out"]["relative"] < 1e-5, eq
    assert static_shapes(new)["out"] == static_shapes(model)["out"]


def test_transpose_pairs_fold_and_cancel():
    model = _matmul_model((1, 2, 6, 4), (1, 2, 4, 6), pre_transpose=True)
    new, changes = rewrite(model)
    folds = [c for c in changes if c.rule == "fold-transposes"]
    assert len(folds) == 1 and "cancel" in folds[0].detail
    assert [n.op_type for n in new.graph.node].count("Transpose") == 0
    assert equivalence(model, new)["out"]["relative"] < 1e-5
    # a pair that does not cancel becomes one transpose
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 3, 4])
    nodes = [helper.make_node("Transpose", ["x"], ["t1"], perm=[0, 2, 1, 3]),
             helper.make_node("Transpose", ["t1"], ["out"], perm=[0, 1, 3, 2])]
    m = helper.make_model(helper.make_graph(nodes, "g", [x], [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)]),
                          opset_imports=[helper.make_opsetid("", 17)])
    new, changes = rewrite(m, ["fold-transposes"])
    assert [n.op_type for n in new.graph.node] == ["Transpose"]
    assert list(new.graph.node[0].attribute[0].ints) == [0, 2, 3, 1]
    assert equivalence(m, new)["out"]["relative"] == 0.0


def test_constant_matmul_is_left_and_broadcast_heads_are_skipped_with_a_reason():
    model = _matmul_model((1, 3, 4), (1, 4, 5), const_b=True)
    new, changes = rewrite(model)
    assert changes == [] and [n.op_type for n in new.graph.node].count("MatMul") == 1
    model = _matmul_model((1, 2, 3, 4), (1, 1, 4, 5))
    new, changes = rewrite(model)
    assert len(changes) == 1 and not changes[0].applied and "broadcast" in changes[0].detail
    assert dynamic_matmuls(new) == ["MatMul node 'mm'"]
    assert equivalence(model, new)["out"]["relative"] == 0.0


def test_unknown_rule_is_a_user_error():
    with pytest.raises(UserError, match="unknown rewrite rule 'nope'"):
        rewrite(_matmul_model((2, 3), (3, 2)), ["nope"])


def test_cli_writes_the_rewrite_and_refuses_bad_input(tmp_path):
    src = tmp_path / "m.onnx"
    onnx.save(_matmul_model((1, 2, 6, 4), (1, 2, 4, 6)), str(src))
    out = tmp_path / "m.rw.onnx"
    res = CliRunner().invoke(main, ["rewrite", str(src), "-o", str(out), "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    assert "MatMuls of two runtime tensors: 1 -> 0" in res.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert [c["rule"] for c in report["changes"] if c["applied"]].count("matmul-to-mul-conv") == 1
    assert report["max_relative_diff"] < 1e-5
    assert dynamic_matmuls(onnx.load(str(out))) == []
    first = out.read_bytes()
    CliRunner().invoke(main, ["rewrite", str(src), "-o", str(out)])
    assert out.read_bytes() == first  # deterministic
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(src.read_bytes()[:40])
    for args in (["rewrite", str(bad), "-o", str(tmp_path / "x.onnx")],
                 ["rewrite", str(tmp_path / "missing.onnx"), "-o", str(tmp_path / "x.onnx")],
                 ["rewrite", str(src), "-o", str(tmp_path / "x.onnx"), "--rule", "nope"]):
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2, res.output
        assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
        assert not (tmp_path / "x.onnx").exists()


@pytest.mark.slow
def test_softmax_attention_model_runs_all_integer_after_the_rewrite(tmp_path):
    """seed000_softmax_mcu: its two attention MatMuls have no integer lowering; rewritten,
    the whole model lowers, and on the NPU profile only the Softmax stays on the CPU."""
    from edgevio import fileio
    from edgevio.check import check
    from edgevio.codegen import targets
    from edgevio.export import export
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize

    src, rewritten = tmp_path / "sm.onnx", tmp_path / "sm.rw.onnx"
    export("seed000_softmax_mcu", src)
    res = CliRunner().invoke(main, ["rewrite", str(src), "-o", str(rewritten)])
    assert res.exit_code == 0, res.output
    assert "MatMuls of two runtime tensors: 2 -> 0" in res.output
    shape = static_shapes(onnx.load(str(src)))["window"]
    calib = {"window": np.random.default_rng(0).standard_normal((64,) + shape[1:]).astype(np.float32)}
    fileio.write_npz(tmp_path / "cal.npz", calib)
    quantize(rewritten, tmp_path / "cal.npz", tmp_path / "sm.rw.q.onnx", sqnr=False, output_bits=8)  # all int8: NPU placement
    prog = lower_qdq(tmp_path / "sm.rw.q.onnx")  # not partial: every node has an integer step
    report = check(prog, targets.load("stm32n6-npu"))
    on_cpu = [s["op"] for s in report["steps"] if s["unit"] == "cpu"]
    assert on_cpu == ["softmax"], on_cpu


def _lstm_model(t=5, n_in=3, hid=4, direction="forward", with_bias=True, init_state=None, batch=1,
                outputs=("Y", "Y_h", "Y_c"), opset=17) -> onnx.ModelProto:
    rng = np.random.default_rng(3)
    dirs = 2 if direction == "bidirectional" else 1
    inits = [numpy_helper.from_array(rng.standard_normal((dirs, 4 * hid, n_in)).astype(np.float32) * 0.5, "W"),
             numpy_helper.from_array(rng.standard_normal((dirs, 4 * hid, hid)).astype(np.float32) * 0.5, "R")]
    ins = ["xs", "W", "R", "", "", "", ""]
    if with_bias:
        inits.append(numpy_helper.from_array(rng.standard_normal((dirs, 8 * hid)).astype(np.float32) * 0.2, "B"))
        ins[3] = "B"
    if init_state == "const":
        inits += [numpy_helper.from_array(rng.standard_normal((dirs, batch, hid)).astype(np.float32) * 0.3, n) for n in ("h0", "c0")]
        ins[5:7] = ["h0", "c0"]
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [batch, t, n_in])
    nodes = [helper.make_node("Transpose", ["x"], ["xs"], perm=[1, 0, 2]),
             helper.make_node("LSTM", ins, list(outputs), name="lstm", hidden_size=hid, direction=direction)]
    outs = [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in outputs if o]
    model = helper.make_model(helper.make_graph(nodes, "g", [x], outs, inits), opset_imports=[helper.make_opsetid("", opset)])
    return onnx.shape_inference.infer_shapes(model)


@pytest.mark.parametrize("kw", [
    {},
    {"direction": "reverse"},
    {"init_state": "const"},
    {"with_bias": False, "outputs": ("Y",)},
    {"outputs": ("", "Y_h")},
])
def test_lstm_unrolls_into_npu_ops_with_the_same_outputs(kw):
    model = _lstm_model(**kw)
    new, changes = rewrite(model)
    assert [c.rule for c in changes if c.applied][:1] == ["lstm-unroll"]
    ops = {n.op_type for n in new.graph.node}
    assert "LSTM" not in ops and ops <= {"Transpose", "Conv", "Slice", "Reshape", "Gemm", "Add", "Split", "Sigmoid",
                                         "Tanh", "Mul", "Concat"}
    eq = equivalence(model, new)
    assert all(v["relative"] < 1e-5 for v in eq.values()), eq


def test_lstm_outside_the_supported_form_is_skipped_with_a_reason():
    for kw, reason in (({"direction": "bidirectional"}, "direction bidirectional"), ({"batch": 2}, "batch 2")):
        model = _lstm_model(**kw)
        new, changes = rewrite(model)
        assert len(changes) == 1 and not changes[0].applied and reason in changes[0].detail
        assert [n.op_type for n in new.graph.node].count("LSTM") == 1


@pytest.mark.parametrize("index", [2, -1])
def test_gather_of_a_constant_index_becomes_slice_and_squeeze(index):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 5, 3])
    nodes = [helper.make_node("Gather", ["x", "i"], ["out"], axis=1)]
    inits = [numpy_helper.from_array(np.array(index, dtype=np.int64), "i")]
    m = onnx.shape_inference.infer_shapes(helper.make_model(
        helper.make_graph(nodes, "g", [x], [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)], inits),
        opset_imports=[helper.make_opsetid("", 17)]))
    new, changes = rewrite(m)
    assert [n.op_type for n in new.graph.node] == ["Slice", "Squeeze"]
    assert equivalence(m, new)["out"]["relative"] == 0.0


@pytest.mark.slow
def test_lstm_model_lowers_fully_after_the_rewrite(tmp_path):
    """seed004_io_lstm: two stacked LSTMs (no integer lowering) and a Gather; rewritten,
    every MAC is on the NPU and only data-movement slices stay on the CPU."""
    from edgevio import fileio
    from edgevio.check import check
    from edgevio.codegen import targets
    from edgevio.export import export
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize

    src, rewritten = tmp_path / "lstm.onnx", tmp_path / "lstm.rw.onnx"
    export("seed004_io_lstm", src)
    res = CliRunner().invoke(main, ["rewrite", str(src), "-o", str(rewritten)])
    assert res.exit_code == 0, res.output
    shape = static_shapes(onnx.load(str(src)))["imu"]
    fileio.write_npz(tmp_path / "cal.npz", {"imu": np.random.default_rng(0).standard_normal((16,) + shape[1:]).astype(np.float32)})
    quantize(rewritten, tmp_path / "cal.npz", tmp_path / "q.onnx", sqnr=False, output_bits=8)  # all int8: NPU placement
    prog = lower_qdq(tmp_path / "q.onnx")
    from edgevio.refint.interpreter import is_batch_vectorizable

    assert is_batch_vectorizable(prog)  # stack-batch-first: no tensor has time on the batch axis
    report = check(prog, targets.load("stm32n6-npu"))
    assert {s["op"] for s in report["steps"] if s["unit"] == "cpu"} == {"slice"}
    assert report["summary"]["npu_mac_share"] == 1.0 and report["summary"]["unlowered_steps"] == 0
    # one copy of each recurrent weight matrix, not one per step
    assert report["memory"]["weights_bytes"] < 700_000


def _gru_model(t=4, n_in=3, hid=5, direction="forward", lbr=1, init_state=None) -> onnx.ModelProto:
    rng = np.random.default_rng(5)
    inits = [numpy_helper.from_array(rng.standard_normal((1, 3 * hid, n_in)).astype(np.float32) * 0.5, "W"),
             numpy_helper.from_array(rng.standard_normal((1, 3 * hid, hid)).astype(np.float32) * 0.5, "R"),
             numpy_helper.from_array(rng.standard_normal((1, 6 * hid)).astype(np.float32) * 0.3, "B")]
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, t, n_in])]
    ins = ["xs", "W", "R", "B", "", ""]
    nodes = [helper.make_node("Transpose", ["x"], ["xs"], perm=[1, 0, 2])]
    if init_state == "const":
        inits.append(numpy_helper.from_array(rng.standard_normal((1, 1, hid)).astype(np.float32), "h0"))
        ins[5] = "h0"
    elif init_state == "input":  # a stateful model: the previous call's hidden state comes in
        inputs.append(helper.make_tensor_value_info("h_in", TensorProto.FLOAT, [1, 1, hid]))
        nodes.append(helper.make_node("Relu", ["h_in"], ["h0"]))
        ins[5] = "h0"
    nodes.append(helper.make_node("GRU", ins, ["Y", "Y_h"], name="gru", hidden_size=hid, direction=direction,
                                  linear_before_reset=lbr))
    outs = [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in ("Y", "Y_h")]
    model = helper.make_model(helper.make_graph(nodes, "g", inputs, outs, inits), opset_imports=[helper.make_opsetid("", 17)])
    return onnx.shape_inference.infer_shapes(model)


@pytest.mark.parametrize("lbr", [0, 1])
@pytest.mark.parametrize("init_state,direction", [(None, "forward"), ("const", "forward"), ("input", "forward"),
                                                  ("const", "reverse"), (None, "reverse")])
def test_gru_unrolls_with_the_same_outputs(lbr, init_state, direction):
    model = _gru_model(lbr=lbr, init_state=init_state, direction=direction)
    new, changes = rewrite(model)
    assert [c.rule for c in changes if c.applied][:1] == ["gru-unroll"]
    assert "GRU" not in {n.op_type for n in new.graph.node}
    eq = equivalence(model, new)
    assert all(v["relative"] < 1e-5 for v in eq.values()), eq


def test_greater_then_cast_becomes_relu_of_sign():
    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [1, 6])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [1, 6])
    nodes = [helper.make_node("Greater", ["a", "b"], ["g"], name="gt"),
             helper.make_node("Cast", ["g"], ["out"], to=TensorProto.FLOAT)]
    m = onnx.shape_inference.infer_shapes(helper.make_model(
        helper.make_graph(nodes, "g", [a, b], [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)]),
        opset_imports=[helper.make_opsetid("", 17)]))
    new, changes = rewrite(m)
    assert [n.op_type for n in new.graph.node] == ["Sub", "Sign", "Relu"]
    assert equivalence(m, new)["out"]["max_abs_diff"] == 0.0
    from helpers import ort_run

    x = np.array([[1.0, -2.0, 3.0, 0.5, 0.0, 7.0]], np.float32)
    y = np.array([[1.0, -3.0, 2.0, 0.5, -0.0, 8.0]], np.float32)  # ties give 0, as Greater does
    assert ort_run(new, {"a": x, "b": y})["out"].tolist() == [[0.0, 1.0, 1.0, 0.0, 0.0, 0.0]]


@pytest.mark.slow
def test_gru_policy_model_compiles_and_runs_bit_exact_after_the_rewrite(tmp_path):
    """seed001_vsvio_mcu: GRUs with a recurrent state input (2, 1, 64), a Greater/Cast
    gate and Gathers; rewritten, every node is int8 and the host firmware matches."""
    from edgevio import fileio
    from edgevio.commands.compile import compile_model
    from edgevio.export import export
    from edgevio.graph.rewrite import _random_feeds
    from edgevio.quant.quantize import quantize
    from edgevio.verify import verify_build

    src, rewritten = tmp_path / "s1.onnx", tmp_path / "s1.rw.onnx"
    export("seed001_vsvio_mcu", src)
    res = CliRunner().invoke(main, ["rewrite", str(src), "-o", str(rewritten)])
    assert res.exit_code == 0, res.output
    assert "gru-unroll" in res.output and "greater-to-sign" in res.output
    fileio.write_npz(tmp_path / "cal.npz", _random_feeds(onnx.load(str(rewritten)), 16, 0))
    report = quantize(rewritten, tmp_path / "cal.npz", tmp_path / "q.onnx", sqnr=False)
    assert not report.get("float_nodes"), report.get("float_nodes")
    compile_model(tmp_path / "q.onnx", "host", tmp_path / "b", n_vectors=3)  # random vectors for a (2, 1, 64) input
    r = verify_build(tmp_path / "b")
    assert r["ok"] and r["bytes_compared"] > 0


def test_stacked_outputs_read_batch_first_become_one_concat():
    """LSTM -> Squeeze(axis 1) -> Transpose(1, 0, 2), as torch exports batch_first: after the
    unroll no tensor has time on the first axis."""
    model = _lstm_model(outputs=("Y",))
    g = model.graph
    g.initializer.append(numpy_helper.from_array(np.array([1], dtype=np.int64), "sq_axes"))
    g.node.extend([helper.make_node("Squeeze", ["Y", "sq_axes"], ["Ys"]),
                   helper.make_node("Transpose", ["Ys"], ["out"], perm=[1, 0, 2])])
    del g.output[:]
    g.output.append(helper.make_tensor_value_info("out", TensorProto.FLOAT, None))
    model = onnx.shape_inference.infer_shapes(model)
    new, changes = rewrite(model)
    assert "stack-batch-first" in [c.rule for c in changes if c.applied]
    shapes = static_shapes(new)
    acts = {o: shapes[o] for n in new.graph.node for o in n.output}
    assert all(s[0] == 1 for s in acts.values()), {k: s for k, s in acts.items() if s[0] != 1}
    assert equivalence(model, new)["out"]["relative"] < 1e-5


def test_an_older_opset_is_converted_first():
    old = _lstm_model(opset=11)
    new, changes = rewrite(old)
    assert changes[0].rule == "opset" and "from opset 11 to 13" in changes[0].detail
    assert "LSTM" not in {n.op_type for n in new.graph.node}
    assert all(v["relative"] < 1e-5 for v in equivalence(old, new).values())


@pytest.mark.parametrize("case", ["part_is_output", "duplicate_part"])
def test_stack_batch_first_leaves_parts_it_cannot_remove(case):
    hid, t_len = 4, 3
    nodes, inputs, parts = [], [], []
    for t in range(t_len):
        inputs.append(helper.make_tensor_value_info(f"h{t}", TensorProto.FLOAT, [1, hid]))
        nodes.append(helper.make_node("Reshape", [f"h{t}", "s4"], [f"r{t}"]))
        parts.append(f"r{t}")
    if case == "duplicate_part":
        parts = [parts[0]] + parts
    nodes += [helper.make_node("Concat", parts, ["cat"], axis=0), helper.make_node("Squeeze", ["cat", "ax1"], ["sq"]),
              helper.make_node("Transpose", ["sq"], ["y"], perm=[1, 0, 2])]
    outs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)]
    if case == "part_is_output":
        outs.append(helper.make_tensor_value_info("r0", TensorProto.FLOAT, None))
    inits = [numpy_helper.from_array(np.array([1, 1, 1, hid], np.int64), "s4"), numpy_helper.from_array(np.array([1], np.int64), "ax1")]
    m = onnx.shape_inference.infer_shapes(helper.make_model(helper.make_graph(nodes, "g", inputs, outs, inits),
                                                            opset_imports=[helper.make_opsetid("", 17)]))
    new, changes = rewrite(m, ["stack-batch-first"])
    assert changes == []
    assert all(v["max_abs_diff"] == 0.0 for v in equivalence(m, new).values())


def test_equivalence_counts_a_nan_where_the_other_model_has_a_number():
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])
    out = [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)]
    ident = helper.make_model(helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], out),
                              opset_imports=[helper.make_opsetid("", 17)])
    nan = helper.make_model(helper.make_graph([helper.make_node("Sqrt", ["x"], ["y"])], "g", [x], out),
                            opset_imports=[helper.make_opsetid("", 17)])
    assert equivalence(ident, nan)["y"]["relative"] == float("inf")  # random inputs: some negative
    assert equivalence(nan, nan)["y"]["relative"] == 0.0  # NaN where both have NaN is agreement


def test_models_the_check_cannot_run_are_one_sentence(tmp_path):
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])
    dynamic = helper.make_model(helper.make_graph(
        [helper.make_node("Relu", ["x"], ["y"])], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 4])]), opset_imports=[helper.make_opsetid("", 17)])
    custom = helper.make_model(helper.make_graph(
        [helper.make_node("Foo", ["x"], ["y"], domain="my")], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])],
        [y]), opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("my", 1)])
    for model, message in ((dynamic, "has a dynamic or missing dimension"), (custom, "onnxruntime cannot run the model")):
        src = tmp_path / "m.onnx"
        onnx.save(model, str(src))
        res = CliRunner().invoke(main, ["rewrite", str(src), "-o", str(tmp_path / "out.onnx")])
        assert res.exit_code == 2, res.output
        assert message in res.output and len(res.output.strip().splitlines()) == 1
        assert not (tmp_path / "out.onnx").exists()
        ok = CliRunner().invoke(main, ["rewrite", str(src), "-o", str(tmp_path / "out.onnx"), "--no-verify"])
        assert ok.exit_code == 0, ok.output
        (tmp_path / "out.onnx").unlink()
