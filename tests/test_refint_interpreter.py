"""The interpreter's compiled plans: built once per program, rebuilt when the program
changes, never serving stale constants; and the fc fast path and BLAS thread choice, which
must never change a value."""

import numpy as np
import pytest

from edgevio.codegen import testmodels
from edgevio.refint import blas
from edgevio.refint import kernels as K
from edgevio.refint.arith import multiply_by_quantized_multiplier as mbqm
from edgevio.refint.arith import quantize_multipliers
from edgevio.refint.interpreter import _compiled, run_program


def _inputs(prog, n=9, seed=0):
    rng = np.random.default_rng(seed)
    return {k: rng.integers(-128, 128, size=(n,) + prog.tensors[k].shape[1:], dtype=np.int8) for k in prog.inputs}


def test_plan_is_reused_until_the_program_changes():
    prog = testmodels.mlp(rounding="single")
    x = _inputs(prog)
    first = run_program(prog, x)
    plan = _compiled(prog)
    assert _compiled(prog) is plan and all(np.array_equal(first[k], v) for k, v in run_program(prog, x).items())

    # a replaced constant: a new plan, and the new weights' results
    key = prog.steps[0].consts["weight"]
    prog.consts[key] = np.zeros_like(prog.consts[key])
    zeroed = run_program(prog, x)
    assert _compiled(prog) is not plan
    fresh = testmodels.mlp(rounding="single")
    fresh.consts[key] = np.zeros_like(fresh.consts[key])
    assert all(np.array_equal(zeroed[k], v) for k, v in run_program(fresh, x).items())

    # a parameter changed in place: rebuilt too
    plan = _compiled(prog)
    prog.steps[0].params["act_min"] = 100
    clamped = run_program(prog, x, keep_all=True)
    assert _compiled(prog) is not plan
    assert clamped[prog.steps[0].outputs[0]].min() >= 100


def test_compiling_freezes_the_constants():
    prog = testmodels.convnet(rounding="single")
    run_program(prog, _inputs(prog, n=2))
    arr = next(iter(prog.consts.values()))
    with pytest.raises(ValueError, match="read-only"):
        arr[...] = 0


def _fc_case(rows, seed):
    rng = np.random.default_rng(seed)
    x = rng.integers(-128, 128, size=(rows, 24), dtype=np.int8)
    x[0] = -128
    x[-1] = 127
    w = rng.integers(-127, 128, size=(40, 24), dtype=np.int8)
    w[0] = 127
    b = rng.integers(-5000, 5000, size=40).astype(np.int32)
    m, s = quantize_multipliers(rng.uniform(1e-4, 0.02, size=40))
    p = {"x_zp": -3, "y_zp": 5, "act_min": -100, "act_max": 120}
    acc = b.astype(np.int64) + (x.astype(np.int64) + 3) @ w.astype(np.int64).T
    want = np.clip(mbqm(acc, m.astype(np.int64), s.astype(np.int64), "single") + 5, -100, 120)
    return x, w, b, m, s, p, want


@pytest.mark.parametrize("rows", [1, 7, 256, 4000])  # 4000 x 40 is past the small-fc path
def test_fc_paths_equal_the_integer_formula(rows):
    x, w, b, m, s, p, want = _fc_case(rows, rows)
    plan = K.fc_plan(w, b, m, s, p, "single")
    assert plan.requant.mode == "fused"
    assert np.array_equal(K.fc_planned(x, plan).astype(np.int64), want)
    assert np.array_equal(K.fc_planned(x, plan).astype(np.int64), want)  # buffers reused


def test_fc_blas_thread_choice_never_changes_a_value():
    x, w, b, m, s, p, want = _fc_case(256, 1)
    plan = K.fc_plan(w, b, m, s, p, "single")
    with blas.one_thread(allow=2):
        got = [K.fc_planned(x, plan) for _ in range(3)]  # the first call times both counts
        inside = blas.threads()
    assert all(np.array_equal(g.astype(np.int64), want) for g in got)
    assert inside == [1] * len(inside)  # a product puts BLAS back to one thread
    assert blas.allowed() == 1


def test_large_runs_go_block_by_block_with_the_same_values(monkeypatch):
    from edgevio.refint import interpreter

    prog = testmodels.convnet(rounding="single")
    x = _inputs(prog, n=23, seed=4)
    whole = run_program(prog, x)
    per_sample = _compiled(prog).per_sample
    monkeypatch.setattr(interpreter, "_BLOCK_ELEMENTS", per_sample * 5)  # blocks of 5 samples
    calls = []
    real = interpreter._run_batch
    monkeypatch.setattr(interpreter, "_run_batch", lambda *a: calls.append(a[-1] - a[-2]) or real(*a))
    blocked = run_program(prog, x)
    assert max(calls) <= 5 and sum(calls) == 23
    assert all(np.array_equal(whole[k], blocked[k]) for k in whole)


def test_changed_outputs_and_a_replaced_constant_at_a_reused_address_rebuild():
    import copy
    import pickle

    prog = testmodels.mlp(rounding="single")
    x = _inputs(prog)
    run_program(prog, x)
    prog.outputs = prog.outputs + ["h0"]  # a former intermediate is now an output: not freed
    assert set(run_program(prog, x)) == set(prog.outputs)
    # a replaced weight whose new array may sit at the freed one's address
    key = prog.steps[0].consts["weight"]
    new = np.array(prog.consts[key][::-1])
    del prog.consts[key]
    prog.consts[key] = new
    fresh = copy.copy(prog)
    fresh.__dict__.pop("_refint_compiled", None)
    want = run_program(fresh, x)
    assert all(np.array_equal(run_program(prog, x)[k], want[k]) for k in want)
    pickle.loads(pickle.dumps(prog))  # the cached plan is not pickled
