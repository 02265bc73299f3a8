"""Graph preparation: constant/shape folding, BatchNorm folding, clean-up — float-exact."""

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edgevio.quant.prepare import prepare
from helpers import ort_run


def _model_with_shape_chain_and_bn():
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((4, 3, 3, 3)).astype(np.float32), "w")
    bn = [numpy_helper.from_array(v.astype(np.float32), n) for v, n in [
        (rng.uniform(0.5, 1.5, 4), "gamma"), (rng.uniform(-0.2, 0.2, 4), "beta"),
        (rng.uniform(-0.5, 0.5, 4), "mean"), (rng.uniform(0.5, 2.0, 4), "var")]]
    idx = numpy_helper.from_array(np.array(0, dtype=np.int64), "idx")
    minus1 = numpy_helper.from_array(np.array([-1], dtype=np.int64), "minus1")
    two = numpy_helper.from_array(np.array(2.0, dtype=np.float32), "two")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1], name="conv"),
        helper.make_node("BatchNormalization", ["c", "gamma", "beta", "mean", "var"], ["b"], epsilon=1e-3, name="bn"),
        helper.make_node("Relu", ["b"], ["r"], name="relu"),
        helper.make_node("Identity", ["r"], ["r2"], name="id"),
        # torch-style dynamic flatten: Shape -> Gather -> Unsqueeze -> Concat -> Reshape
        helper.make_node("Shape", ["r2"], ["s"], name="shape"),
        helper.make_node("Gather", ["s", "idx"], ["s0"], axis=0, name="gather"),
        helper.make_node("Unsqueeze", ["s0", "zero_axes"], ["s0u"], name="unsq"),
        helper.make_node("Concat", ["s0u", "minus1"], ["newshape"], axis=0, name="cat"),
        helper.make_node("Reshape", ["r2", "newshape"], ["flat"], name="reshape"),
        helper.make_node("Div", ["flat", "two"], ["y"], name="div"),
    ]
    zero_axes = numpy_helper.from_array(np.array([0], dtype=np.int64), "zero_axes")
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 6, 6])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 144])],
                              [w, idx, minus1, two, zero_axes] + bn)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_prepare_folds_shape_chains_and_batchnorm_exactly():
    model = _model_with_shape_chain_and_bn()
    onnx.checker.check_model(model)
    prepared, stats = prepare(model, "test")
    ops = [n.op_type for n in prepared.graph.node]
    assert ops == ["Conv", "Relu", "Reshape", "Mul"], ops
    assert stats["folded_batchnorm"] == 1 and stats["folded_constants"] >= 4 and stats["removed_passthrough"] == 1
    x = {"x": np.random.default_rng(1).standard_normal((5, 3, 6, 6)).astype(np.float32)}
    a, b = ort_run(model, x)["y"], ort_run(prepared, x)["y"]
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_standalone_batchnorm_becomes_mul_add():
    rng = np.random.default_rng(2)
    bn = [numpy_helper.from_array(v.astype(np.float32), n) for v, n in [
        (rng.uniform(0.5, 1.5, 3), "gamma"), (rng.uniform(-0.2, 0.2, 3), "beta"),
        (rng.uniform(-0.5, 0.5, 3), "mean"), (rng.uniform(0.5, 2.0, 3), "var")]]
    graph = helper.make_graph([helper.make_node("BatchNormalization", ["x", "gamma", "beta", "mean", "var"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 8])], bn)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    prepared, _ = prepare(model, "test")
    assert [n.op_type for n in prepared.graph.node] == ["Mul", "Add"]
    x = {"x": rng.standard_normal((4, 3, 8)).astype(np.float32)}
    np.testing.assert_allclose(ort_run(model, x)["y"], ort_run(prepared, x)["y"], rtol=1e-5, atol=1e-6)


def test_batchnorm_after_gemm_is_folded():
    rng = np.random.default_rng(3)
    inits = [numpy_helper.from_array(rng.standard_normal((6, 5)).astype(np.float32), "w"),
             numpy_helper.from_array(rng.standard_normal(6).astype(np.float32), "b")]
    inits += [numpy_helper.from_array(v.astype(np.float32), n) for v, n in [
        (rng.uniform(0.5, 1.5, 6), "gamma"), (rng.uniform(-0.2, 0.2, 6), "beta"),
        (rng.uniform(-0.5, 0.5, 6), "mean"), (rng.uniform(0.5, 2.0, 6), "var")]]
    nodes = [helper.make_node("Gemm", ["x", "w", "b"], ["g"], transB=1, name="gemm"),
             helper.make_node("BatchNormalization", ["g", "gamma", "beta", "mean", "var"], ["y"], name="bn")]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 5])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 6])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    prepared, stats = prepare(model, "test")
    assert [n.op_type for n in prepared.graph.node] == ["Gemm"] and stats["folded_batchnorm"] == 1
    x = {"x": rng.standard_normal((4, 5)).astype(np.float32)}
    np.testing.assert_allclose(ort_run(model, x)["y"], ort_run(prepared, x)["y"], rtol=1e-5, atol=1e-5)
