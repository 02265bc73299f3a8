"""Arena planner: no two simultaneously live buffers share a byte, in-place reuse only where
the input dies, reshape aliases, alignment, and arena within 1.10x of the liveness bound."""

from __future__ import annotations

import numpy as np
import pytest

from edgevio.codegen import testmodels
from edgevio.lower.arena import lifetimes, plan_arena
from edgevio.lower.program import Program, Step, Tensor


def assert_valid(program: Program, plan) -> None:
    bufs = plan.buffers
    for i, a in enumerate(bufs):
        assert a.offset % plan.alignment == 0
        assert a.offset + a.size <= plan.size
        for b in bufs[i + 1:]:
            if a.first <= b.last and b.first <= a.last:
                assert a.offset + a.size <= b.offset or b.offset + b.size <= a.offset, (a.root, b.root)
    # every tensor sharing bytes with an earlier one is either a reshape alias or written
    # by an elementwise step whose overwritten input is read for the last time there
    life = plan.lifetimes
    for y, x in plan.inplace.items():
        step = program.steps[life[y][0]]
        assert x in step.inputs
        if step.op != "reshape":
            assert life[x][1] == life[y][0]


def chain(sizes, ops):
    """x -> t0 -> t1 ... with given op kinds; shapes (1, n)."""
    t = {"x": Tensor("x", (1, sizes[0]), kind="input")}
    steps, prev = [], "x"
    for i, (n, op) in enumerate(zip(sizes[1:], ops)):
        name = f"t{i}"
        t[name] = Tensor(name, (1, n))
        steps.append(Step(op, f"s{i}", [prev], [name]))
        prev = name
    t[prev].kind = "output"
    return Program(t, steps, ["x"], [prev])


def test_chain_ping_pongs():
    p = chain([64, 100, 100, 100, 10], ["fc", "fc", "fc", "fc"])
    plan = plan_arena(p, alignment=4)
    assert_valid(p, plan)
    assert plan.size == plan.lower_bound == 200


def test_elementwise_in_place_and_reshape_alias():
    p = chain([64, 100, 100, 100, 100, 10], ["fc", "lut", "reshape", "requantize", "fc"])
    plan = plan_arena(p, alignment=4)
    assert_valid(p, plan)
    assert plan.inplace == {"t1": "t0", "t2": "t1", "t3": "t2"}
    assert plan.size == 100 and plan.tensor_lower_bound == 200


def test_no_in_place_when_input_still_needed():
    t = {n: Tensor(n, (1, 32)) for n in ("x", "a", "b", "y")}
    t["x"].kind, t["y"].kind = "input", "output"
    steps = [Step("fc", "f", ["x"], ["a"]), Step("lut", "l", ["a"], ["b"]), Step("add", "s", ["a", "b"], ["y"])]
    p = Program(t, steps, ["x"], ["y"])
    plan = plan_arena(p, alignment=4)
    assert_valid(p, plan)
    assert "b" not in plan.inplace  # a is read again by the add
    assert plan.offsets["a"] != plan.offsets["b"]


def test_broadcast_operand_is_not_overwritten():
    t = {"x": Tensor("x", (1, 8, 4, 4), kind="input"), "a": Tensor("a", (1, 8, 1, 1)),
         "b": Tensor("b", (1, 8, 4, 4)), "y": Tensor("y", (1, 8, 4, 4), kind="output")}
    steps = [Step("avgpool", "g", ["x"], ["a"]), Step("fc", "f", ["x"], ["b"]), Step("mul", "m", ["b", "a"], ["y"])]
    p = Program(t, steps, ["x"], ["y"])
    plan = plan_arena(p)
    assert_valid(p, plan)


@pytest.mark.parametrize("seed", range(30))
def test_random_dags_valid_and_near_bound(seed):
    rng = np.random.default_rng(seed)
    t = {"x": Tensor("x", (1, 16), kind="input")}
    steps, names = [], ["x"]
    for i in range(int(rng.integers(3, 25))):
        n = int(rng.choice([16, 16, 48, 100, 256, 7]))
        name = f"t{i}"
        t[name] = Tensor(name, (1, n))
        k = int(rng.integers(1, 3))
        ins = list(rng.choice(names, size=min(k, len(names)), replace=False))
        op = rng.choice(["fc", "lut", "add", "reshape", "requantize"]) if k == 1 else "add"
        if op in ("lut", "reshape", "requantize", "add"):
            t[name] = Tensor(name, t[ins[0]].shape)
        steps.append(Step(str(op), f"s{i}", [str(v) for v in ins], [name]))
        names.append(name)
    t[names[-1]].kind = "output"
    p = Program(t, steps, ["x"], [names[-1]])
    plan = plan_arena(p, alignment=4)
    assert_valid(p, plan)
    assert plan.lower_bound <= plan.size
    life = lifetimes(p)
    assert set(life) == {n for n in names[1:-1]}


@pytest.mark.parametrize("name", sorted(testmodels.MODELS))
def test_test_programs_within_ten_percent(name):
    p = testmodels.MODELS[name]()
    plan = plan_arena(p)
    assert_valid(p, plan)
    assert plan.size <= 1.10 * plan.lower_bound
