"""Compile-time proof that every int32 accumulator and requantization input fits.

The C kernels accumulate in int32 and requantize int64 values assuming |x| < 2^31; the
reference interpreter computes in int64/float64. The two agree exactly only where no
intermediate overflows int32, so each step's worst case is bounded from its constants
and the int8 input range, and a step that could overflow is refused, naming it.
Bounds are on |bias| + sum |w| * max|x - zp|, which also covers every partial sum, so
the kernels' summation order does not matter.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from edgevio.errors import UserError
from edgevio.lower.program import Program, Step
from edgevio.refint import tflite_softmax
from edgevio.refint.arith import multiply_by_quantized_multiplier as requant

LIMIT = 2**31 - 1


def _xmax(zp: int, lo: int = -128, hi: int = 127) -> int:
    return max(abs(int(lo) - int(zp)), abs(int(hi) - int(zp)))


def value_ranges(program: Program) -> dict[str, tuple[int, int]]:
    """int8 range each tensor can take: its producer's clamp where it has one (a fused ReLU
    gives [y_zp, 127]), else the full int8 range. Tightens the conv/fc bounds. (int16
    tensors feed only concat and reshape, which take their full range: not listed.)"""
    out: dict[str, tuple[int, int]] = {}
    for s in program.steps:
        if program.tensors[s.outputs[0]].dtype == "int16":
            continue
        if "act_min" in s.params and "act_max" in s.params:
            out[s.outputs[0]] = (max(-128, int(s.params["act_min"])), min(127, int(s.params["act_max"])))
    return out


def _check_multipliers(step: Step, mult, shift) -> None:
    m = np.asarray(mult, dtype=np.int64).ravel()
    s = np.asarray(shift, dtype=np.int64).ravel()
    if m.size and (m.min() < 0 or m.max() > LIMIT):
        raise UserError(f"step {step.name!r} has a requantization multiplier outside [0, 2^31).")
    if s.size and (s.min() < -31 or s.max() > 30):
        raise UserError(f"step {step.name!r} has a requantization shift outside [-31, 30].")


def _refuse(step: Step, bound: int, why: str) -> None:
    where = f" (ONNX {step.source})" if step.source else ""
    raise UserError(f"step {step.name!r}{where} could overflow int32: {why} reaches {bound} > 2^31-1; "
                    "split the layer or narrow its input range.")


def _shifted(step: Step, v: int, ls: int, why: str) -> int:
    if not 0 <= ls <= 31:
        raise UserError(f"step {step.name!r} has left_shift {ls} outside [0, 31].")
    if v << ls > LIMIT:
        _refuse(step, v << ls, why)
    return v << ls


def folded_bias(program: Program, step: Step, ranges: dict[str, tuple[int, int]] | None = None):
    """bias' = bias - x_zp * sum(w) per output channel (int32), for the conv/fc kernels that
    accumulate raw int8 x * w onto it (ev_gemm.c, ev_dwconv.c), when that summation order is
    proved safe: |bias'| + sum |w| * max|x| <= 2^31-1 bounds every partial sum whatever the
    order; None when it is not (the step keeps the x - x_zp kernels, bounded above)."""
    c = {r: program.consts[k] for r, k in step.consts.items()}
    w = c["weight"].astype(np.int64).reshape(c["weight"].shape[0], -1)
    lo, hi = (ranges or {}).get(step.inputs[0], (-128, 127))
    b = c["bias"].astype(np.int64).ravel() if "bias" in c else np.zeros(w.shape[0], dtype=np.int64)
    folded = b - int(step.params["x_zp"]) * w.sum(axis=1)
    bound = np.abs(folded) + np.abs(w).sum(axis=1) * max(abs(int(lo)), abs(int(hi)))
    if w.size and int(bound.max()) > LIMIT:
        return None
    return folded.astype(np.int32)


def step_bound(program: Program, step: Step, ranges: dict[str, tuple[int, int]] | None = None) -> int:
    """Largest |int32 intermediate| the step can produce; raises UserError past int32."""
    p, c = step.params, {r: program.consts[k] for r, k in step.consts.items()}
    op = step.op
    if op in ("conv", "fc"):
        lo, hi = (ranges or {}).get(step.inputs[0], (-128, 127))
        w = np.abs(c["weight"].astype(np.int64)).reshape(c["weight"].shape[0], -1).sum(axis=1)
        b = np.abs(c["bias"].astype(np.int64)) if "bias" in c else np.zeros_like(w)
        bound = int((b + w * _xmax(p["x_zp"], lo, hi)).max()) if w.size else 0
        _check_multipliers(step, c["multiplier"], c["shift"])
        if bound > LIMIT:
            _refuse(step, bound, "|bias| + sum |w| * max|x - x_zp|")
        return bound
    if op in ("add", "sub"):
        ls = int(p["left_shift"])
        bound = max(_xmax(p["a_zp"]), _xmax(p["b_zp"])) << ls
        for m, s in (("a_mult", "a_shift"), ("b_mult", "b_shift"), ("y_mult", "y_shift")):
            _check_multipliers(step, p[m], p[s])
        if bound > LIMIT:
            _refuse(step, bound, "(x - zp) << left_shift")
        # the rescaled operands are summed in int32 (TFLite) before the output requantization
        total = sum(int(abs(requant(_xmax(p[zp]) << ls, p[m], p[s], program.rounding)))
                    for zp, m, s in (("a_zp", "a_mult", "a_shift"), ("b_zp", "b_mult", "b_shift")))
        if total > LIMIT:
            _refuse(step, total, "|a rescaled| + |b rescaled|")
        return max(bound, total)
    ls = int(p.get("left_shift", 0))
    if op == "mul":
        _check_multipliers(step, p["y_mult"], p["y_shift"])
        return _shifted(step, _xmax(p["a_zp"]) * _xmax(p["b_zp"]), ls, "(a - a_zp) * (b - b_zp) << left_shift")
    if op == "requantize":
        _check_multipliers(step, p["mult"], p["shift"])
        return _shifted(step, _xmax(p["x_zp"]), ls, "(x - x_zp) << left_shift")
    if op == "concat":
        worst = 0
        for name, q in zip(step.inputs, p["inputs"]):
            if not q.get("identity"):
                _check_multipliers(step, q["mult"], q["shift"])
                wide = program.tensors[name].dtype == "int16"
                worst = max(worst, _xmax(q["zp"], -32768, 32767) if wide else _xmax(q["zp"]))
        return _shifted(step, worst, ls, "(x - zp) << left_shift")
    if op == "avgpool":
        kh, kw = p["kernel"]
        _check_multipliers(step, c["multiplier"], c["shift"])
        return _shifted(step, _xmax(p["x_zp"]) * kh * kw, ls, "sum(x - x_zp) << left_shift")
    if op == "softmax":
        if "prob_bits" not in p:
            raise UserError(f"step {step.name!r} is a softmax lowered by an earlier edgevio (a Q16 exp table, not "
                            "TFLite's); lower the model again.")
        y_shape = program.tensors[step.outputs[0]].shape
        n = y_shape[p["axis"] % len(y_shape)]
        table = tflite_softmax.exp_table(p["input_multiplier"], p["input_left_shift"], p["diff_min"], program.rounding)
        if not np.array_equal(c["exp_table"], table):
            raise UserError(f"step {step.name!r} has a softmax exp table that is not TFLite's for its input scaling.")
        if not 0 <= p["prob_bits"] <= 23:
            raise UserError(f"step {step.name!r} has softmax prob_bits {p['prob_bits']} outside [0, 23].")
        _check_multipliers(step, p["y_mult"], p["y_shift"])
        bound = n * (1 << (31 - tflite_softmax.ACCUMULATION_INTEGER_BITS))  # exp(0) is 2^19 in Q12.19
        if bound > LIMIT:
            _refuse(step, bound, "the sum of a row's exps (Q12.19)")
        return max(bound, _shifted(step, 1 << p["prob_bits"], ls, "the probability << left_shift"))
    if op == "layernorm":
        # the kernel's int64 steps hold for C <= 2^16 and eps <= 2^40; its int32 n * gamma + beta
        # for |n| <= sqrt(C - 1) 2^F < 2^15, |gamma| < 2^14, |beta| <= 2^29 (program.py)
        n = program.tensors[step.outputs[0]].shape[-1]
        half = ((n - 1).bit_length() + 1) // 2
        g, b = np.abs(c["gamma"].astype(np.int64)), np.abs(c["beta"].astype(np.int64))
        _check_multipliers(step, p["y_mult"], p["y_shift"])
        if n > 1 << 16 or not 0 <= int(p["eps"]) <= 1 << 40 or not 0 <= int(p["frac_bits"]) <= 15 - half:
            raise UserError(f"step {step.name!r} has layernorm parameters outside the kernel's range "
                            f"(C {n}, eps {p['eps']}, frac_bits {p['frac_bits']}).")
        if g.size != n or b.size != n or g.max() >= 1 << 14 or b.max() > 1 << 29:
            raise UserError(f"step {step.name!r} has layernorm gamma or beta outside |gamma| < 2^14, |beta| <= 2^29.")
        return int((g.max() << 15) + b.max())
    return 0


def check_program(program: Program) -> dict[str, Any]:
    """Bound every step; returns {step name: bound} for the report."""
    ranges = value_ranges(program)
    return {s.name: step_bound(program, s, ranges) for s in program.steps}
