"""int16 graph outputs (quantize --output-bits 16): per producer kind (fc, conv, add, sub,
mul, concat of int16 and int8 inputs, reshape) a small torch model through quantize ->
onnxruntime (com.microsoft int16 Q/DQ) -> lower -> reference interpreter -> compile ->
verify on the host, byte-exact; outputs whose producer has no int16 kernel stay int8 and the
report says why; check puts int16 steps on the CPU."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from edgevio import fileio
from edgevio.check import WIDE_REASON, check
from edgevio.codegen import targets
from edgevio.commands.compile import compile_model
from edgevio.lower.from_qdq import lower_qdq
from edgevio.quant.quantize import format_report, quantize
from edgevio.refint.interpreter import dequantize_outputs, quantize_inputs, run_program
from edgevio.refint.ortcheck import differences, int16_output_tolerance, isolated_steps
from edgevio.verify import verify_build
from helpers import agreement

torch = pytest.importorskip("torch")
nn = torch.nn


class Fc(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Linear(6, 12), nn.Linear(12, 5)

    def forward(self, x):
        return self.b(torch.relu(self.a(x)))


class Conv(nn.Module):  # 1-D conv output, and its flatten (reshape) as a second output
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Conv1d(6, 8, 3, padding=1), nn.Conv1d(8, 3, 3, stride=2, padding=1)
        self.c = nn.Conv1d(8, 2, 1)

    def forward(self, x):
        h = torch.relu(self.a(x))
        return self.b(h), torch.flatten(self.c(h), 1)


class AddSubMul(nn.Module):
    def __init__(self):
        super().__init__()
        self.a, self.b, self.c = nn.Linear(6, 4), nn.Linear(6, 4), nn.Linear(6, 4)

    def forward(self, x):
        return self.a(x) + self.b(x), self.a(x) - 3.0 * self.c(x), self.b(x) * self.c(x)


class Head(nn.Module):  # the demo's pose head: Concat(fc, add, and an int8-only sigmoid)
    def __init__(self):
        super().__init__()
        self.pos, self.r, self.s = nn.Linear(6, 3), nn.Linear(6, 4), nn.Linear(6, 2)

    def forward(self, x):
        return torch.cat([self.pos(x), self.r(x) + x[:, :4] * 0.1, torch.sigmoid(self.s(x))], dim=1)


class Soft(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Linear(6, 5)

    def forward(self, x):
        return torch.softmax(self.a(x), dim=1)


class Shared(nn.Module):  # y0 is an output and the input of y1's layer
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Linear(6, 4), nn.Linear(4, 3)

    def forward(self, x):
        y0 = self.a(x)
        return y0, self.b(y0)


MODELS = {"fc": (Fc, (6,)), "conv": (Conv, (6, 16)), "add_sub_mul": (AddSubMul, (6,)), "head": (Head, (6,)),
          "softmax": (Soft, (6,)), "shared": (Shared, (6,))}


def _export(name, root):
    cls, shape = MODELS[name]
    torch.manual_seed(len(name))
    model = cls().eval()
    n_out = len(model(torch.zeros((1,) + shape))) if isinstance(model(torch.zeros((1,) + shape)), tuple) else 1
    fp = root / f"{name}.onnx"
    torch.onnx.export(model, (torch.zeros((1,) + shape),), str(fp), input_names=["x"],
                      output_names=[f"y{i}" for i in range(n_out)], opset_version=17, dynamo=False)
    rng = np.random.default_rng(0)
    calib = root / f"{name}.calib.npz"
    fileio.write_npz(calib, {"x": rng.standard_normal((200,) + shape).astype(np.float32)})
    return fp, calib, shape


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    root = tmp_path_factory.mktemp("int16")
    out = {}
    for name in MODELS:
        fp, calib, shape = _export(name, root)
        reps = {bits: quantize(fp, calib, root / f"{name}.{bits}.q.onnx", output_bits=bits) for bits in (8, 16)}
        out[name] = (root, fp, shape, reps)
    return out


WIDE_STEP = {"fc": {"fc"}, "conv": {"conv", "reshape"}, "add_sub_mul": {"add", "sub", "mul"}, "head": {"concat", "fc", "add"}}


@pytest.mark.parametrize("name", sorted(WIDE_STEP))
def test_outputs_are_int16_through_quantize_and_lowering(quantized, name):
    root, fp, shape, reps = quantized[name]
    rep = reps[16]
    assert rep["output_bits"] == 16 and sorted(rep["int16_outputs"]) == sorted(rep["output_sqnr_db"])
    assert "(int16)" in format_report(rep)
    q = root / f"{name}.16.q.onnx"
    model = onnx.load(str(q))
    onnx.checker.check_model(model)
    wide_q = [n for n in model.graph.node if n.op_type == "QuantizeLinear" and n.domain == "com.microsoft"]
    assert wide_q and all(o.domain != "com.microsoft" or o.version == 1 for o in model.opset_import)
    prog = lower_qdq(q)
    assert all(prog.tensors[o].dtype == "int16" and prog.tensors[o].zero_point == 0 for o in prog.outputs)
    writers = {s.op for s in prog.steps if prog.tensors[s.outputs[0]].dtype == "int16"}
    assert writers == WIDE_STEP[name]
    # inputs of int16 writers stay int8, except concat's and reshape's
    for s in prog.steps:
        if s.op not in ("concat", "reshape"):
            assert all(prog.tensors[i].dtype == "int8" for i in s.inputs)
    held = {"x": np.random.default_rng(5).standard_normal((80,) + shape).astype(np.float32)}
    ref = run_program(prog, quantize_inputs(prog, held))
    assert all(ref[q].dtype == np.int16 for q in prog.float_outputs.values())
    # and the int16 output is the finer one: SQNR against float above the int8 build's
    assert min(rep["output_sqnr_db"].values()) > min(reps[8]["output_sqnr_db"].values())
    deq = dequantize_outputs(prog, ref)
    assert all(v.dtype == np.float32 for v in deq.values())


@pytest.mark.parametrize("name", sorted(WIDE_STEP))
def test_onnxruntime_agrees_step_by_step_and_within_the_upstream_tolerance(quantized, name):
    """Every step fed onnxruntime's own inputs (int16 steps too) is within 1 LSB of it. End
    to end an int16 output is compared in real units: 1 LSB plus onnxruntime's float32 error
    plus what the int8 inputs of its step, as far as they differ from onnxruntime's, move it
    by (helpers.int16_output_tolerance)."""
    root, _, shape, _ = quantized[name]
    q = root / f"{name}.16.q.onnx"
    prog = lower_qdq(q)
    held = {"x": np.random.default_rng(5).standard_normal((80,) + shape).astype(np.float32)}
    steps = isolated_steps(q, prog, held)
    for step, got, ref in steps.values():
        worst, same = agreement(ref, got[step.outputs[0]])
        assert worst <= 1 and same >= 0.98, f"{step.name} ({step.op}): max {worst} LSB, {same:.2%} identical"
        if prog.tensors[step.outputs[0]].dtype == "int16":  # no cancellation here: the bound admits no 2 LSB
            assert (int16_output_tolerance(prog, step.outputs[0], {"": np.zeros(len(ref))}) < 2).all()
    got = next(iter(steps.values()))[1]  # onnxruntime's every tensor, end to end
    ref = run_program(prog, quantize_inputs(prog, held), keep_all=True)
    diffs = differences(prog, got, ref)
    for out in prog.outputs:
        assert (diffs[out] <= int16_output_tolerance(prog, out, diffs)).all(), out


def test_output_with_no_int16_kernel_stays_int8_and_says_why(quantized):
    root, _, _, reps = quantized["softmax"]
    rep = reps[16]
    assert rep["int16_outputs"] == [] and "y0" in rep["int8_outputs"]
    assert "Softmax" in rep["int8_outputs"]["y0"]
    assert "output y0 stays int8 with --output-bits 16: its producer" in format_report(rep)
    prog = lower_qdq(root / "softmax.16.q.onnx")
    assert all(t.dtype == "int8" for t in prog.tensors.values() if t.kind != "const")


def test_output_read_inside_the_graph_stays_int8(quantized):
    root, _, _, reps = quantized["shared"]
    rep = reps[16]
    assert rep["int16_outputs"] == ["y1"] and rep["int8_outputs"] == {"y0": "it is also read inside the graph"}
    prog = lower_qdq(root / "shared.16.q.onnx")
    assert [prog.tensors[prog.float_outputs[k]].dtype for k in ("y0", "y1")] == ["int8", "int16"]


def test_output_bits_8_is_all_int8_and_bad_bits_refused(quantized, tmp_path):
    root, fp, _, reps = quantized["head"]
    assert reps[8]["int16_outputs"] == []
    prog = lower_qdq(root / "head.8.q.onnx")
    assert {t.dtype for t in prog.tensors.values() if t.kind != "const"} == {"int8"}
    with pytest.raises(Exception, match="output bits 12 is not one of 8, 16"):
        quantize(fp, root / "head.calib.npz", tmp_path / "x.onnx", output_bits=12)


def test_check_puts_int16_steps_on_the_cpu_and_counts_two_bytes(quantized):
    root, _, _, _ = quantized["head"]
    prog = lower_qdq(root / "head.16.q.onnx", partial=True)
    rep = check(prog, targets.load("stm32n6-npu"))
    wide = [s for s, st in zip(rep["steps"], prog.steps) if prog.tensors[st.outputs[0]].dtype == "int16"]
    assert wide and all(s["unit"] == "cpu" and s["reasons"] == [WIDE_REASON] for s in wide)
    assert rep["summary"]["int16_outputs"] == prog.outputs
    assert rep["memory"]["io_bytes"] == 6 + 2 * 9  # int8 input (6), int16 output (9 values)


@pytest.mark.parametrize("name", sorted(WIDE_STEP))
def test_compile_verify_host_bit_exact(quantized, tmp_path, name):
    root = quantized[name][0]
    build = compile_model(root / f"{name}.16.q.onnx", "cortex-m55", tmp_path / "b", n_vectors=100, seed=1)["out"]
    r = verify_build(build, sim="host")
    prog = lower_qdq(root / f"{name}.16.q.onnx")
    assert r["bytes_compared"] == 100 * sum(prog.tensors[o].nbytes for o in prog.outputs)
    assert r["bytes_differing"] == 0, r["first_mismatch"]


@pytest.mark.slow
@pytest.mark.arm
@pytest.mark.qemu
def test_qemu_m55_bit_exact_every_producer(quantized, tmp_path):
    for name in sorted(WIDE_STEP):
        root = quantized[name][0]
        build = compile_model(root / f"{name}.16.q.onnx", "cortex-m55", tmp_path / name, n_vectors=100, seed=1)["out"]
        r = verify_build(build, sim="qemu")
        assert r["vectors"] == 100 and r["bytes_differing"] == 0, (name, r["first_mismatch"])


def _widened(seed: int, rounding: str):
    """testmodels.random_program with every conv/fc/add/sub/mul output made int16: zero
    point 0, int16 clamp, and a 256x finer scale (requantization shift + 8), so the random
    geometry (strides, pads, dilations, groups, broadcasts) runs through ev_wide.c."""
    from edgevio.codegen import testmodels as programs

    p = programs.random_program(seed, rounding)
    widened = 0
    for s in p.steps:
        t = p.tensors[s.outputs[0]]
        if s.op not in ("conv", "fc", "add", "sub", "mul") or t.kind != "output":
            continue
        t.dtype, t.zero_point, t.scale = "int16", 0, t.scale / 256
        s.params.update(y_zp=0, act_min=-32768, act_max=32767)
        if s.op in ("conv", "fc"):
            key = s.consts["shift"]
            p.consts[key] = np.minimum(p.consts[key] + 8, 30).astype(np.int32)
        else:
            s.params["y_shift"] = min(int(s.params["y_shift"]) + 8, 30)
        widened += 1
    return p, widened


@pytest.mark.parametrize("seed", range(4))
def test_random_geometry_int16_outputs_bit_exact(tmp_path, seed):
    p, widened = _widened(seed, "single" if seed % 2 else "double")
    assert widened >= 2
    (tmp_path / "prog").mkdir()
    p.save(tmp_path / "prog")
    compile_model(tmp_path / "prog", "host", tmp_path / "b", n_vectors=100, seed=seed)
    r = verify_build(tmp_path / "b", sanitize=True)
    assert r["bytes_differing"] == 0, r["first_mismatch"]
    assert r["bytes_compared"] == 100 * sum(p.tensors[o].nbytes for o in p.outputs)


@pytest.mark.slow
@pytest.mark.arm
@pytest.mark.qemu
@pytest.mark.parametrize("seed", [0, 1])
def test_random_geometry_int16_outputs_bit_exact_m55(tmp_path, seed):
    p, _ = _widened(seed, "single" if seed % 2 else "double")
    (tmp_path / "prog").mkdir()
    p.save(tmp_path / "prog")
    compile_model(tmp_path / "prog", "cortex-m55", tmp_path / "b", n_vectors=100, seed=seed)
    r = verify_build(tmp_path / "b", sim="qemu")
    assert r["vectors"] == 100 and r["bytes_differing"] == 0, r["first_mismatch"]


class CancelSub(nn.Module):  # a small difference of two large tensors: y's LSB ~2^18 times finer than a's
    def __init__(self):
        super().__init__()
        self.a, self.b = nn.Linear(6, 4), nn.Linear(6, 4)
        with torch.no_grad():
            self.b.weight.copy_(self.a.weight * 1.001)
            self.b.bias.copy_(self.a.bias)

    def forward(self, x):
        return self.a(x) * 100 - self.b(x) * 100


@pytest.fixture(scope="module")
def cancel_sub(tmp_path_factory):
    root = tmp_path_factory.mktemp("cancel")
    torch.manual_seed(0)
    fp = root / "c.onnx"
    torch.onnx.export(CancelSub().eval(), (torch.zeros(1, 6),), str(fp), input_names=["x"], output_names=["y"],
                      opset_version=17, dynamo=False)
    x = {"x": np.random.default_rng(0).standard_normal((200, 6)).astype(np.float32) * 3}
    fileio.write_npz(root / "c.npz", x)
    quantize(fp, root / "c.npz", root / "c.q.onnx", output_bits=16, sqnr=False)
    return root / "c.q.onnx", {"x": x["x"][:120]}


@pytest.mark.parametrize("rounding", ["single", "double"])
def test_int16_sub_is_near_exact_where_onnxruntime_is_not(cancel_sub, rounding):
    """onnxruntime computes DQ(a) - DQ(b) in float32: at |a| ~ 500 a float32 ulp is ~2 LSB of
    this y, so it errs by up to ~3 LSB; the integer sub (left_shift 22) stays within 0.62 (0.97 at int8 ADD's 20)."""
    q, held = cancel_sub
    prog = lower_qdq(q, rounding)
    (step, got, ref), = [v for v in isolated_steps(q, prog, held).values() if v[0].op == "sub"]
    ta, tb, ty = (prog.tensors[t] for t in step.inputs + step.outputs)
    a, b = (got[t].astype(np.float64) - prog.tensors[t].zero_point for t in step.inputs)
    exact = (a * np.float32(ta.scale) - b * np.float32(tb.scale)) / np.float32(ty.scale)
    inside = np.abs(exact) < 32000  # not saturated
    assert inside.mean() > 0.9
    assert np.abs(ref - exact)[inside].max() <= 0.62  # 0.5 + two operand roundings of 2^-22 (0.06 LSB each here)
    f32 = lambda v, t: (v.astype(np.float32) * np.float32(t.scale))  # noqa: E731
    ort_f32 = np.clip(np.rint((f32(a, ta) - f32(b, tb)) / np.float32(ty.scale)), -32768, 32767)
    assert np.array_equal(got[step.outputs[0]], ort_f32)  # onnxruntime is exactly float32 arithmetic ...
    assert np.abs(got[step.outputs[0]] - exact)[inside].max() > 1  # ... more than 1 LSB from exact here


def test_end_to_end_tolerance_covers_upstream_int8_differences(cancel_sub):
    """Double rounding: the fcs differ from onnxruntime by 1 int8 LSB now and then, which is
    tens of thousands of LSB of this int16 y; the tolerance accounts for exactly that."""
    q, held = cancel_sub
    prog = lower_qdq(q, "double")
    got = next(iter(isolated_steps(q, prog, held).values()))[1]
    ref = run_program(prog, quantize_inputs(prog, held), keep_all=True)
    diffs = differences(prog, got, ref)
    (out,) = prog.outputs
    tol = int16_output_tolerance(prog, out, diffs)
    assert diffs[out].max() > 1000 and (diffs[out] <= tol).all()
    assert (tol[diffs[out] <= 3] < 6).any()  # where upstream agrees: 1 + onnxruntime's float32 error (3.8 LSB)


@pytest.mark.parametrize("name", sorted(WIDE_STEP))
def test_small_batches_write_int16_outputs_as_the_generic_path(quantized, name):
    """A small run (the interpreter's bound run, with int8 buffers of its own for its table,
    GEMM and lut steps) gives every int16 step's values as the generic path (every tensor
    kept) does, values past the int8 range included."""
    from edgevio.refint.interpreter import Session

    root, _, shape, _ = quantized[name]
    prog = lower_qdq(root / f"{name}.16.q.onnx")
    sess = Session(prog)
    wide = [s.outputs[0] for s in prog.steps if prog.tensors[s.outputs[0]].dtype == "int16"]
    held = quantize_inputs(prog, {"x": 4 * np.random.default_rng(6).standard_normal((2,) + shape).astype(np.float32)})
    generic = sess.run(held, keep_all=True)
    assert any(np.abs(generic[k].astype(np.int64)).max() > 127 for k in wide)  # a truncation would show
    for n in (1, 2):
        bound = sess.run({k: np.ascontiguousarray(v[:n]) for k, v in held.items()})
        for k, v in bound.items():
            assert v.dtype == np.int16 and np.array_equal(v, generic[k][:n]), k


# An add / mul writing int16 with a one-element operand (a scalar constant, or a size-1
# activation in a batch of 1) once went through the int8 lookup table and came back int8.
from edgevio.codegen import testmodels as _codegen_testmodels  # noqa: E402
from edgevio.refint import kernels as K  # noqa: E402
from edgevio.refint.interpreter import run_program as _run_program  # noqa: E402


def _int16_step(op, const_shape):
    b = _codegen_testmodels._B(0, "single")
    b.tensor("x", (1, 16), scale=0.05, zp=3)
    b.const_tensor("c", const_shape)
    b.consts["c"][...] = 100
    b.tensor("y", (1, 16), scale=0.0005, zp=0)
    b.t["y"].dtype = "int16"
    if op == "add":
        b.addsub("add", "s", "x", "c", "y")
    else:
        b.mul("s", "x", "c", "y")
    b.steps[-1].params.update(act_min=-32768, act_max=32767)
    return b.program(["x"], ["y"])


@pytest.mark.parametrize("const_shape", [(1,), (1, 16)], ids=["scalar", "row"])
@pytest.mark.parametrize("op", ["add", "mul"])
def test_int16_elementwise_with_a_const_operand(op, const_shape):
    prog = _int16_step(op, const_shape)
    x = np.arange(-128, 128, dtype=np.int8).reshape(16, 16)
    got = _run_program(prog, {"x": x})["y"]
    p, c = prog.steps[0].params, prog.consts["c"]
    want = K._add_sub_direct(x, c, p, "single") if op == "add" else K._mul_direct(x, c, p, "single")
    assert got.dtype == np.int16
    assert np.array_equal(got, want)


def test_int16_add_of_a_one_element_activation_in_a_batch_of_one():
    """The same through an activation: x (1, 16) + s (1, 1) runs right in a batch of 2 but
    truncated in a batch of 1 (s then has one element)."""
    b = _codegen_testmodels._B(1, "single")
    b.tensor("x", (1, 16), scale=0.05, zp=3)
    b.tensor("s", (1, 1), scale=0.05, zp=-2)
    b.tensor("y", (1, 16), scale=0.0005, zp=0)
    b.t["y"].dtype = "int16"
    b.addsub("add", "a", "x", "s", "y")
    b.steps[-1].params.update(act_min=-32768, act_max=32767)
    prog = b.program(["x", "s"], ["y"])
    x = np.arange(-128, 128, dtype=np.int8).reshape(16, 16)
    s = np.full((16, 1), 100, np.int8)
    pairs = _run_program(prog, {"x": x[:2], "s": s[:2]})["y"]
    one = _run_program(prog, {"x": x[:1], "s": s[:1]})["y"]
    assert one.dtype == pairs.dtype == np.int16
    assert np.array_equal(one[0], pairs[0])
