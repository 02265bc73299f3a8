"""QDQ writer corner cases seen on zoo models: shared constants, tiny weights beside a big bias."""

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edgevio import fileio
from edgevio.lower.from_qdq import lower_qdq
from edgevio.quant.quantize import quantize
from edgevio.refint.interpreter import dequantize_outputs, quantize_inputs, run_program
from helpers import ort_run


def _save(model, path):
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())


def test_shared_weight_and_bias_feed_two_layers_of_different_input_scales(tmp_path):
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((4, 4, 1)).astype(np.float32), "w")
    b = numpy_helper.from_array(rng.standard_normal(4).astype(np.float32), "b")
    ten = numpy_helper.from_array(np.array(10.0, np.float32), "ten")
    nodes = [helper.make_node("Conv", ["x", "w", "b"], ["c1"], name="conv1"),
             helper.make_node("Mul", ["x", "ten"], ["x10"], name="scale"),
             helper.make_node("Conv", ["x10", "w", "b"], ["c2"], name="conv2"),
             helper.make_node("Add", ["c1", "c2"], ["y"], name="add")]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 9])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 9])], [w, b, ten])
    _save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "m.onnx")
    fileio.write_npz(tmp_path / "c.npz", {"x": rng.standard_normal((64, 4, 9)).astype(np.float32)})
    quantize(tmp_path / "m.onnx", tmp_path / "c.npz", tmp_path / "q.onnx")
    q = onnx.load(str(tmp_path / "q.onnx"))
    onnx.checker.check_model(q, full_check=True)
    outs = [o for n in q.graph.node for o in n.output]
    assert len(outs) == len(set(outs))
    assert sum(1 for i in q.graph.initializer if i.name.startswith("w") and i.name.endswith("_quantized")) == 1
    prog = lower_qdq(tmp_path / "q.onnx")
    x = {"x": rng.standard_normal((20, 4, 9)).astype(np.float32)}
    ref = dequantize_outputs(prog, run_program(prog, quantize_inputs(prog, x)))["y"]
    np.testing.assert_allclose(ref, ort_run(tmp_path / "q.onnx", x)["y"], atol=1.01 * prog.tensors[prog.outputs[0]].scale)


def test_tiny_weights_beside_a_large_bias_keep_the_bias_in_int32(tmp_path):
    w = np.full((2, 3), 1e-3, np.float32)
    w[1] = 1e-9  # a dead channel with a live bias
    nodes = [helper.make_node("Gemm", ["x", "w", "b"], ["y"], transB=1, name="fc")]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])],
                          [numpy_helper.from_array(w, "w"), numpy_helper.from_array(np.array([0.5, 40.0], np.float32), "b")])
    _save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), tmp_path / "m.onnx")
    fileio.write_npz(tmp_path / "c.npz", {"x": np.random.default_rng(1).uniform(-1, 1, (32, 3)).astype(np.float32)})
    quantize(tmp_path / "m.onnx", tmp_path / "c.npz", tmp_path / "q.onnx")
    prog = lower_qdq(tmp_path / "q.onnx")
    y = dequantize_outputs(prog, run_program(prog, quantize_inputs(prog, {"x": np.zeros((1, 3), np.float32)})))["y"]
    assert abs(y[0, 1] - 40.0) < 0.5 and abs(y[0, 0] - 0.5) < 0.5
