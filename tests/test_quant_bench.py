"""bench.quant_bench's own arithmetic: the error attribution's partial QDQ models and the
input-dependent SQNR, on a small test model (seconds)."""

import numpy as np
import onnx

from bench import quant_bench
from edgevio import fileio, testmodels
from edgevio.quant.quantize import quantize
from helpers import ort_run


def test_only_quantized_keeps_or_removes_activation_round_trips(tmp_path):
    f, c, q = tmp_path / "mlp.onnx", tmp_path / "mlp.calib.npz", tmp_path / "mlp.q.onnx"
    testmodels.export("mlp", f)
    fileio.write_npz(c, testmodels.calibration("mlp", 64))
    quantize(f, c, q, sqnr=False, bias_correction="off")
    qmodel = onnx.load(str(q))
    held = testmodels.calibration("mlp", 50, seed=3)
    same = quant_bench._only_quantized(qmodel, lambda t: True)
    assert np.array_equal(ort_run(same, held)["y"], ort_run(qmodel, held)["y"])
    none = quant_bench._only_quantized(qmodel, lambda t: False)
    onnx.checker.check_model(none)
    inits = {i.name for i in none.graph.initializer}
    assert not [n for n in none.graph.node if n.op_type == "QuantizeLinear" and n.input[0] not in inits]
    ref = ort_run(f, held)["y"]
    full_err = np.abs(ort_run(qmodel, held)["y"] - ref).mean()
    assert np.abs(ort_run(none, held)["y"] - ref).mean() < full_err  # weights alone cost less than everything


def test_input_dependent_sqnr_ignores_the_outputs_constant(tmp_path, monkeypatch):
    ref = np.stack([np.full(4, 10.0) + 0.01 * i for i in range(8)])  # a constant and a small ramp
    outs = {"f": {"y": ref}, "q": {"y": ref + 0.001}}
    monkeypatch.setattr("edgevio.infer.run_onnxruntime", lambda path, data: outs[path])
    total, centered = quant_bench._sqnrs("f", "q", {})
    assert total > 80 and abs(centered - 10 * np.log10((ref - ref.mean(axis=0)).var() / 1e-6)) < 0.01
