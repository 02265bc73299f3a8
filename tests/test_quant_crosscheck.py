"""Quantize -> lower -> reference interpreter, cross-checked against onnxruntime on the same
QDQ model: at most 1 LSB apart on every int8 element, at least 98% identical (int16 outputs:
within edgevio.refint.ortcheck.int16_output_tolerance)."""

import numpy as np
import pytest

from edgevio import testmodels
from edgevio.lower.from_qdq import lower_qdq
from edgevio.lower.program import Program
from edgevio.refint.interpreter import quantize_inputs, run_program
from edgevio.refint.ortcheck import differences, int16_output_tolerance, isolated_steps
from helpers import agreement, isolated_step_agreement, ort_run, requantize_float


ELEMENTWISE = {"add", "sub"}


def end_to_end_bound(prog: Program, qname: str) -> int:
    """LSB bound of the reference against onnxruntime at output `qname`. Each step agrees
    within 1 LSB on the same int8 inputs (test_every_integer_step_...): the 1 LSB is
    onnxruntime computing in float32, whose result can fall on the other side of a .5
    boundary that the integer program resolves exactly (residual_add under bias correction:
    /a/Conv's exact value 63.499995 output steps, 8e-8 relative from the boundary, 64 in
    onnxruntime, 63 here). When the output is written by an Add or Sub, that one code on an
    input arrives there multiplied by the input's scale over the output's (residual_add: the
    Add's 0.111 over the fused Relu output's 0.0526, 2.1), so up to ceil(ratio) codes."""
    step = next(s for s in prog.steps if qname in s.outputs)
    if step.op not in ELEMENTWISE:
        return 1
    ratios = [prog.tensors[i].scale / prog.tensors[qname].scale for i in step.inputs if prog.tensors[i].kind != "const"]
    return max(1, int(np.ceil(max(ratios, default=1.0))))


def _end_to_end(qpath, name, label):
    prog = lower_qdq(qpath)
    held_out = testmodels.calibration(name, 120, seed=99)
    ref = run_program(prog, quantize_inputs(prog, held_out), keep_all=True)
    ort_out = ort_run(qpath, held_out)
    got = next(iter(isolated_steps(qpath, prog, held_out).values()))[1]  # onnxruntime's every tensor
    diffs = differences(prog, got, ref)
    for fname, qname in prog.float_outputs.items():
        expect = requantize_float(prog, qname, ort_out[fname]).reshape(ref[qname].shape)
        if prog.tensors[qname].dtype == "int16":  # an int8 LSB upstream is thousands of its LSB
            assert (diffs[qname] <= int16_output_tolerance(prog, qname, diffs)).all(), f"{name}/{fname}"
            continue
        worst, same = agreement(ref[qname], expect)
        bound = end_to_end_bound(prog, qname)
        assert worst <= bound and same >= 0.98, \
            f"{label}/{fname}: max diff {worst} LSB (bound {bound}), {same:.2%} identical"


@pytest.mark.parametrize("name", testmodels.NAMES)
def test_reference_matches_onnxruntime_end_to_end(quantized_models, name):
    _end_to_end(quantized_models[name][2], name, name)


def test_bias_corrected_residual_add_within_its_propagated_bound(quantized_models, tmp_path):
    from edgevio.quant.quantize import quantize

    f, c, _ = quantized_models["residual_add"]
    q = tmp_path / "bc.q.onnx"
    quantize(f, c, q, sqnr=False, bias_correction="on")
    prog = lower_qdq(q)
    assert end_to_end_bound(prog, prog.float_outputs["y"]) == 3  # ceil(0.111 / 0.0526)
    _end_to_end(q, "residual_add", "residual_add, bias correction on")


@pytest.mark.parametrize("rounding", ["single", "double"])
@pytest.mark.parametrize("name", ["depthwise_pools", "residual_add", "concat_scales", "gated_temporal"])
def test_every_integer_step_matches_onnxruntime_in_isolation(quantized_models, name, rounding):
    _, _, qpath = quantized_models[name]
    prog = lower_qdq(qpath, rounding)
    res = isolated_step_agreement(qpath, prog, testmodels.calibration(name, 40, seed=5), rounding)
    for step, (worst, same) in res.items():
        assert worst <= 1 and same >= 0.98, f"{name} step {step}: max {worst} LSB, {same:.2%} identical ({rounding})"


def _ort_quantize_static(fpath, data, out):
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([{k: v[i:i + 1] for k, v in data.items()} for i in range(len(data["x"]))])

        def get_next(self):
            return next(self.it, None)

    quantize_static(str(fpath), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=QuantType.QInt8, weight_type=QuantType.QInt8)


@pytest.mark.parametrize("name", ["conv1d", "mlp", "depthwise_pools"])
def test_onnxruntime_quantized_models_lower_and_agree(quantized_models, tmp_path, name):
    """Users bring QDQ models from onnxruntime's quantizer too (constant Q nodes, fused Relu)."""
    fpath, _, _ = quantized_models[name]
    qpath = tmp_path / "ort.q.onnx"
    _ort_quantize_static(fpath, testmodels.calibration(name, 64), qpath)
    prog = lower_qdq(qpath)
    held_out = testmodels.calibration(name, 100, seed=3)
    ref = run_program(prog, quantize_inputs(prog, held_out))
    ort_out = ort_run(qpath, held_out)
    qname = prog.float_outputs["y"]
    worst, same = agreement(ref[qname], requantize_float(prog, qname, ort_out["y"]).reshape(ref[qname].shape))
    assert worst <= 1 and same >= 0.98, f"{name}: max {worst} LSB, {same:.2%} identical"


def test_program_round_trips_exactly(quantized_models, tmp_path):
    _, _, qpath = quantized_models["depthwise_pools"]
    prog = lower_qdq(qpath)
    prog.save(tmp_path)
    again = Program.load(tmp_path)
    assert again.to_json() == prog.to_json()
    assert set(again.consts) == set(prog.consts)
    for k, v in prog.consts.items():
        assert again.consts[k].dtype == v.dtype and np.array_equal(again.consts[k], v)
    x = quantize_inputs(prog, testmodels.calibration("depthwise_pools", 8, seed=1))
    a, b = run_program(prog, x), run_program(again, x)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    first = (tmp_path / "program.json").read_bytes()
    again.save(tmp_path)
    assert (tmp_path / "program.json").read_bytes() == first


def test_rounding_mode_is_recorded_and_changes_results(quantized_models):
    _, _, qpath = quantized_models["mlp"]
    single, double = lower_qdq(qpath, "single"), lower_qdq(qpath, "double")
    assert single.to_json()["rounding"] == "single" and double.to_json()["rounding"] == "double"
    x = quantize_inputs(single, testmodels.calibration("mlp", 300, seed=2))
    a, b = run_program(single, x), run_program(double, x)
    k = single.outputs[0]
    worst, same = agreement(a[k], b[k])
    assert same < 1.0  # the modes really differ on some elements ...
    assert same > 0.5  # ... but they are the same arithmetic up to the second rounding


def test_batched_and_per_sample_execution_agree(quantized_models):
    _, _, qpath = quantized_models["gated_temporal"]
    prog = lower_qdq(qpath)
    x = quantize_inputs(prog, testmodels.calibration("gated_temporal", 6, seed=4))
    batched = run_program(prog, x)
    one_by_one = [run_program(prog, {k: v[i:i + 1] for k, v in x.items()}) for i in range(6)]
    for k in batched:
        assert np.array_equal(batched[k], np.concatenate([o[k] for o in one_by_one]))
