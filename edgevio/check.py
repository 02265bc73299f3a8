"""`edgevio check`: where each integer step runs on a target, what memory the model needs
there, and a first-order cost estimate.

The target profile is the data (target_profiles/*.toml, DESIGN section 2):
- `[[ops]]` entries name an integer step op, the unit it runs on ("npu" or "cpu"), and
  constraints. A constraint is a boolean expression over the step's facts (step_facts) and
  the sentence reported when it is false, with what then happens: `else = "cpu"` (the step
  falls back to the CPU) or `else = "slow"` (it stays on the accelerator, decomposed). A
  step op with no entry runs on the CPU ("not in the target's operator table").
- `[cost]` gives clocks and throughputs: cycles = MACs / (macs_per_cycle * utilization)
  + elements / elements_per_cycle + a fixed cost per step (epoch set-up) on the NPU;
  MACs * cycles_per_mac + elements * cycles_per_element on the CPU. A first-order model,
  calibrated on few data points (see the profiles): it ranks layers and tells NPU from CPU
  time; it is not a cycle-accurate simulation. No [cost], no estimate.
- `[memory.*]` and `[codegen]` regions: weights and the planned activation arena must fit.
"""

from __future__ import annotations

import ast
import math
import re
from typing import Any

from edgevio.codegen import targets
from edgevio.codegen.emit import scratch_bytes
from edgevio.codegen.targets import TargetProfile
from edgevio.errors import UserError
from edgevio.lower import arena
from edgevio.lower.program import Program, Step

UNITS = ("npu", "cpu")


# ---- constraint expressions: comparisons and arithmetic over named facts, nothing else ----
_ALLOWED = (ast.Expression, ast.BoolOp, ast.And, ast.Or, ast.UnaryOp, ast.Not, ast.USub, ast.Compare,
            ast.Eq, ast.NotEq, ast.Lt, ast.LtE, ast.Gt, ast.GtE, ast.In, ast.NotIn, ast.Name, ast.Load,
            ast.Constant, ast.Tuple, ast.List, ast.BinOp, ast.Add, ast.Sub, ast.Mult, ast.FloorDiv, ast.Mod)


# bounds that keep a hostile profile from exhausting memory or recursion: an expression's
# length and size, its constants, and a message's replacement fields and their widths
MAX_EXPR_CHARS = 400
MAX_EXPR_NODES = 200
MAX_CONSTANT = 2**53
MAX_MESSAGE_CHARS = 400
MAX_FORMAT_WIDTH = 64


def compile_expr(expr: str, where: str):
    """A checked, compiled constraint expression (UserError naming `where` if not allowed)."""
    if len(expr) > MAX_EXPR_CHARS:
        raise UserError(f"{where}: constraint is {len(expr)} characters long (at most {MAX_EXPR_CHARS}).")
    try:
        tree = ast.parse(expr, mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        raise UserError(f"{where}: constraint {expr!r} is not a valid expression.") from None
    nodes = list(ast.walk(tree))
    if len(nodes) > MAX_EXPR_NODES:
        raise UserError(f"{where}: constraint {expr!r} has {len(nodes)} syntax nodes (at most {MAX_EXPR_NODES}).")
    for node in nodes:
        if not isinstance(node, _ALLOWED):
            raise UserError(f"{where}: constraint {expr!r} uses {type(node).__name__}, which constraints may not.")
        if isinstance(node, ast.Constant) and not (
                isinstance(node.value, (int, float)) and not isinstance(node.value, bool) and abs(node.value) <= MAX_CONSTANT
                or isinstance(node.value, (bool, str)) and len(str(node.value)) <= 64):
            raise UserError(f"{where}: constraint {expr!r} has a constant outside what constraints compare "
                            f"(numbers up to 2^53, strings up to 64 characters).")
        # arithmetic on numbers only: `[0] * 3000000000` or `"a" * 10**9` would allocate gigabytes
        if isinstance(node, ast.BinOp) and any(
                isinstance(side, (ast.List, ast.Tuple)) or isinstance(side, ast.Constant) and isinstance(side.value, str)
                for side in (node.left, node.right)):
            raise UserError(f"{where}: constraint {expr!r} does arithmetic on a list or a string; only numbers may be.")
    return compile(tree, where, "eval")


# the facts step_facts gives each op (a message may name only these): name -> a sample value
# of its type, to try a message's format specs on when the profile loads
_COMMON_FACTS = {"op": "conv", "rank": 4, "batch": 1, "out_elements": 1, "in_elements": 1, "inputs": 1, "macs": 1}
_WINDOW_FACTS = {k: 1 for k in ("channels", "height", "width", "out_channels", "out_height", "out_width", "kernel_h",
                                "kernel_w", "stride_h", "stride_w", "dilation_h", "dilation_w", "line_buffer")}
_OP_FACTS = {
    "conv": {**_WINDOW_FACTS, "groups": 1, "depthwise": False, "one_d": False},
    "maxpool": _WINDOW_FACTS, "avgpool": _WINDOW_FACTS,
    "fc": {"in_features": 1, "out_features": 1, "positions": 1},
    **{op: {"broadcast": 0, "const_operand": False} for op in ("add", "sub", "mul")},
    "concat": {"axis": 0}, "softmax": {"axis": 0}, "lut": {"function": "Sigmoid"},
}


def fact_samples(op: str) -> dict[str, Any]:
    """The facts step_facts gives a step of `op`, each with a sample value of its type."""
    return {**_COMMON_FACTS, **_OP_FACTS.get(op, {})}


def check_message(message: str, where: str, op: str | None = None) -> None:
    """A constraint message: plain {fact} fields with short format specs (no attribute or
    index lookups, no widths that allocate gigabytes)."""
    import string

    if len(message) > MAX_MESSAGE_CHARS:
        raise UserError(f"{where}: message is {len(message)} characters long (at most {MAX_MESSAGE_CHARS}).")
    try:
        fields = list(string.Formatter().parse(message))
    except ValueError as exc:
        raise UserError(f"{where}: message {message!r} is not a valid template ({exc}).") from None
    for _text, name, spec, conv in fields:
        if name is None:
            continue
        if not name.isidentifier():
            raise UserError(f"{where}: message field {{{name}}} must name a fact (letters, digits, '_').")
        widths = [int(n) for n in re.findall(r"\d+", spec or "")]
        if "{" in (spec or "") or any(w > MAX_FORMAT_WIDTH for w in widths) or conv not in (None, "r", "s"):
            raise UserError(f"{where}: message field {{{name}:{spec}}} has a format beyond the allowed "
                            f"(widths and precisions up to {MAX_FORMAT_WIDTH}).")
    if op is None:
        return
    # the fields must be facts of this op, and their specs must format them: checked here,
    # not first when a step fails the constraint (a passing constraint never formats it)
    samples = fact_samples(op)
    unknown = [name for _t, name, _s, _c in fields if name is not None and name not in samples]
    if unknown:
        raise UserError(f"{where}: message field {{{unknown[0]}}} names an unknown fact of op {op!r} "
                        f"(facts: {', '.join(sorted(samples))}).")
    try:
        message.format(**samples)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{where}: message {message!r} does not format the facts of op {op!r} ({exc}).") from None


def evaluate(code, facts: dict[str, Any], where: str) -> bool:
    try:
        return bool(eval(code, {"__builtins__": {}}, facts))  # noqa: S307 - only the nodes allowed above
    except NameError as exc:
        raise UserError(f"{where}: constraint names an unknown fact ({exc}).") from None
    except (TypeError, ZeroDivisionError, ValueError, OverflowError, MemoryError, RecursionError) as exc:
        raise UserError(f"{where}: constraint cannot be evaluated on this step ({exc}).") from None


# ---- facts about one step -------------------------------------------------------------------
def _macs(prog: Program, step: Step) -> int:
    p = step.params
    if step.op == "cpu":  # a node edgevio could not lower (partial lowering): counted there
        return int(p.get("macs", 0))
    if step.op == "conv":
        w = prog.consts[step.consts["weight"]]
        co, ci_g, kh, kw = w.shape
        _, _, ho, wo = p["y_shape4"]
        return int(co * ho * wo * ci_g * kh * kw)
    if step.op == "fc":
        n, k = prog.consts[step.consts["weight"]].shape
        rows = math.prod(prog.tensors[step.inputs[0]].shape[:-1])
        return int(rows * n * k)
    return 0


def step_facts(prog: Program, step: Step) -> dict[str, Any]:
    """What constraints may test. Shapes are per sample with batch 1 first."""
    p = step.params
    out = prog.tensors[step.outputs[0]]
    ins = [prog.tensors[n] for n in step.inputs]
    facts: dict[str, Any] = {
        "op": step.op, "rank": max(len(t.shape) for t in ins + [out]), "batch": out.shape[0] if out.shape else 1,
        "out_elements": out.size, "in_elements": sum(t.size for t in ins), "inputs": len(ins), "macs": _macs(prog, step),
    }
    if step.op in ("conv", "maxpool", "avgpool"):
        _, c, h, w = p["x_shape4"]
        _, co, ho, wo = p["y_shape4"]
        if step.op == "conv":
            kh, kw = prog.consts[step.consts["weight"]].shape[2:]
        else:
            kh, kw = p["kernel"]
        facts.update(channels=c, height=h, width=w, out_channels=co, out_height=ho, out_width=wo,
                     kernel_h=int(kh), kernel_w=int(kw), stride_h=p["strides"][0], stride_w=p["strides"][1],
                     dilation_h=p.get("dilations", [1, 1])[0], dilation_w=p.get("dilations", [1, 1])[1],
                     line_buffer=int(w) * int(c))
    if step.op == "conv":
        g = p["groups"]
        facts.update(groups=g, depthwise=(g == facts["channels"] and g > 1), one_d=(facts["height"] == 1 and facts["kernel_h"] == 1))
    if step.op == "fc":
        # its rows are positions, not samples: a (rows, K) x (K, N) product with constant
        # weights is one pointwise conv over `positions` (the NPU runs it as such), whatever
        # the rank; only the model's own batch (its inputs' leading dimension) is a batch
        n, k = prog.consts[step.consts["weight"]].shape
        model_batch = min((prog.tensors[i].shape[0] for i in prog.inputs if prog.tensors[i].shape), default=1)
        facts.update(in_features=int(k), out_features=int(n), positions=math.prod(ins[0].shape[:-1]),
                     batch=int(model_batch))
    if step.op in ("add", "sub", "mul"):
        shapes = [tuple(t.shape) for t in ins]
        facts.update(broadcast=sum(s != tuple(out.shape) for s in shapes), const_operand=any(t.kind == "const" for t in ins))
    if step.op in ("concat", "softmax"):
        facts.update(axis=p["axis"] % len(out.shape))
    if step.op == "lut":
        # the ONNX op the table stands for (programs from hand-built tables may not say)
        facts.update(function=str(p.get("function") or "a table of unnamed function"))
    return facts


# ---- the profile's operator table -----------------------------------------------------------
class _Rule:
    def __init__(self, entry: dict[str, Any], where: str):
        self.op = entry.get("op")
        if not isinstance(self.op, str):
            raise UserError(f"{where}: an [[ops]] entry needs op = \"<integer step op>\".")
        self.unit = entry.get("unit", "npu")
        if self.unit not in UNITS:
            raise UserError(f"{where}: op {self.op!r} has unit {self.unit!r}; expected one of {', '.join(UNITS)}.")
        self.note = entry.get("note", "")
        if not isinstance(self.note, str):
            raise UserError(f"{where}: op {self.op!r} has note = {self.note!r}; expected a string.")
        constraints = entry.get("constraints", [])
        if not isinstance(constraints, list):
            raise UserError(f"{where}: op {self.op!r} has constraints = {constraints!r}; expected an array of "
                            "{ require = \"...\", message = \"...\" } tables.")
        self.constraints = []
        for i, c in enumerate(constraints):
            here = f"{where}: op {self.op!r} constraint {i + 1}"
            if not isinstance(c, dict) or not isinstance(c.get("require"), str) or not isinstance(c.get("message"), str):
                raise UserError(f"{here} needs require = \"...\" and message = \"...\".")
            effect = c.get("else", "cpu")
            if effect not in ("cpu", "slow"):
                raise UserError(f"{here}: else = {effect!r}; expected \"cpu\" or \"slow\".")
            check_message(c["message"], here, self.op)
            self.constraints.append((compile_expr(c["require"], here), c["require"], str(c["message"]), effect))


def rules(profile: TargetProfile) -> dict[str, _Rule]:
    where = f"target profile {profile.path or profile.name}"
    table = {}
    entries = profile.raw.get("ops", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise UserError(f"{where}: ops = {entries!r} must be [[ops]] tables (op = \"...\", unit = ...).")
    for entry in entries:
        rule = _Rule(entry, where)
        if rule.op in table:
            raise UserError(f"{where}: op {rule.op!r} has two [[ops]] entries.")
        table[rule.op] = rule
    return table


WIDE_REASON = "int16 tensor (quantize --output-bits 16): the Neural-ART takes int8 activations only"


def place(prog: Program, step: Step, table: dict[str, _Rule], default_unit: str) -> dict[str, Any]:
    """The unit a step runs on and why: the reasons are the failed constraints' sentences."""
    facts = step_facts(prog, step)
    if step.op == "cpu":
        return {"unit": "cpu", "reasons": [f"{step.params['onnx_op']}: {step.params['reason']}"], "notes": [], "facts": facts}
    if not table:
        return {"unit": default_unit, "reasons": [], "notes": [], "facts": facts}
    rule = table.get(step.op)
    if rule is None:
        return {"unit": "cpu", "reasons": [f"{step.op} is not in the target's operator table"], "notes": [], "facts": facts}
    unit, reasons, notes = rule.unit, [], []
    if rule.unit == "cpu":  # the table puts it on the CPU: the note says why
        reasons.append(rule.note or f"{step.op} runs on the CPU on this target")
    elif rule.note:
        notes.append(rule.note)
    for code, expr, message, effect in rule.constraints:
        if not evaluate(code, facts, f"op {step.op!r} constraint {expr!r}"):
            try:
                sentence = message.format(**facts)
            except (KeyError, IndexError, ValueError) as exc:
                raise UserError(f"op {step.op!r}: constraint message {message!r} names an unknown fact ({exc}).") from None
            if effect == "cpu":
                unit = "cpu"
                reasons.append(sentence)
            else:
                notes.append(sentence)
    # after the table: only a step the table would give the NPU is moved off it by its int16
    # tensors (on a CPU-only target the table's own reason stands)
    if unit == "npu" and any(prog.tensors[n].dtype == "int16" for n in step.inputs + step.outputs):
        unit = "cpu"
        reasons.append(WIDE_REASON)
    return {"unit": unit, "reasons": reasons, "notes": notes, "facts": facts}


# ---- cost -----------------------------------------------------------------------------------
_COST_KEYS = ("cpu_hz", "cpu_cycles_per_mac", "cpu_cycles_per_element",
              "npu_hz", "npu_macs_per_cycle", "npu_utilization", "npu_elements_per_cycle", "npu_cycles_per_step",
              "npu_depthwise_macs_per_cycle")
# see stm32n6-npu.toml; depthwise convs at the dense rate unless the profile says otherwise
_COST_DEFAULTS = dict(zip(_COST_KEYS, (800e6, 0.34, 93.0, 800e6, 288.0, 0.5, 16.0, 11000.0, 144.0)))


def cost_model(profile: TargetProfile) -> dict[str, float] | None:
    """The profile's [cost] coefficients (unset ones from the defaults), or None without [cost]."""
    if "cost" not in profile.raw:
        return None
    where = f"target profile {profile.path or profile.name}"
    if not isinstance(profile.raw["cost"], dict):
        raise UserError(f"{where}: cost = {profile.raw['cost']!r} must be a [cost] table.")
    given = dict(profile.raw["cost"])
    per_op = given.pop("cpu_ops", {})
    fitted_to = given.pop("fitted_to", None)  # the figures the coefficients were fitted to (check prints it)
    if fitted_to is not None and not isinstance(fitted_to, str):
        raise UserError(f"{where}: [cost] fitted_to = {fitted_to!r} must be a string.")
    unknown = sorted(set(given) - set(_COST_DEFAULTS))
    if unknown:
        raise UserError(f"{where}: unknown [cost] key {unknown[0]!r} "
                        f"(known: {', '.join(sorted(_COST_DEFAULTS))}).")
    for k, v in given.items():  # TOML booleans are Python ints: not a clock or a throughput
        if not _number(v):
            raise UserError(f"{where}: [cost] {k} = {v!r} is not a number.")
    model = {k: float(given.get(k, v)) for k, v in _COST_DEFAULTS.items()}
    for k, v in model.items():
        if not (v > 0 and math.isfinite(v)):
            raise UserError(f"{where}: [cost] {k} = {v} must be a positive finite number.")
    # per step op CPU coefficients ([cost.cpu_ops], fitted by bench/cost_fit.py), else the global pair
    if not isinstance(per_op, dict):
        raise UserError(f"{where}: [cost] cpu_ops = {per_op!r} must be a table of "
                        "op = { cycles_per_mac = number, cycles_per_element = number }.")
    ops = {}
    for op, c in per_op.items():
        pair = (c.get("cycles_per_mac", 0.0), c.get("cycles_per_element", 0.0)) if isinstance(c, dict) else None
        if (pair is None or set(c) - {"cycles_per_mac", "cycles_per_element"}
                or not all(_number(v) and v >= 0 and math.isfinite(v) for v in pair)):
            raise UserError(f"{where}: [cost.cpu_ops] {op} = {c!r} must be "
                            "{ cycles_per_mac = number >= 0, cycles_per_element = number >= 0 }.")
        ops[op] = (float(pair[0]), float(pair[1]))
    model["cpu_ops"] = ops
    model["fitted_to"] = fitted_to
    return model


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def step_cycles(unit: str, facts: dict[str, Any], cost: dict[str, float]) -> float:
    if facts["op"] == "reshape":  # moves no data: its output aliases its input
        return 0.0
    elements = facts["out_elements"]
    if unit == "npu":
        if facts.get("depthwise"):  # one channel per kernel: the accelerators' MAC arrays mostly idle
            mac_cycles = facts["macs"] / cost["npu_depthwise_macs_per_cycle"]
        else:
            mac_cycles = facts["macs"] / (cost["npu_macs_per_cycle"] * cost["npu_utilization"])
        return (mac_cycles
                + elements / cost["npu_elements_per_cycle"] + cost["npu_cycles_per_step"])
    per_mac, per_element = cost["cpu_ops"].get(facts["op"], (cost["cpu_cycles_per_mac"], cost["cpu_cycles_per_element"]))
    return facts["macs"] * per_mac + elements * per_element


# ---- the whole check ------------------------------------------------------------------------
def check(prog: Program, profile: TargetProfile) -> dict[str, Any]:
    """The report: per step placement, reasons and cost; memory against the regions; totals."""
    table = rules(profile)
    cost = cost_model(profile)
    default_unit = "cpu"
    steps, seconds = [], {"npu": 0.0, "cpu": 0.0}
    for step in prog.steps:
        pl = place(prog, step, table, default_unit)
        entry = {"step": step.name, "op": step.op, "source": step.source, "unit": pl["unit"],
                 "reasons": pl["reasons"], "notes": pl["notes"], "macs": pl["facts"]["macs"],
                 "out_elements": pl["facts"]["out_elements"], "cycles": None, "us": None}
        if cost is not None:
            cycles = step_cycles(pl["unit"], pl["facts"], cost)
            secs = cycles / cost[f"{pl['unit']}_hz"]
            seconds[pl["unit"]] += secs
            entry.update(cycles=round(cycles), us=round(secs * 1e6, 2))
        steps.append(entry)
    # the C back end's kernel scratch, as compile plans it (cpu steps have none)
    plan = arena.plan_arena(prog, profile.alignment, scratch=scratch_bytes(prog))
    unlowered = [s for s in prog.steps if s.op == "cpu"]
    weights = arena.weights_bytes(prog) + sum(int(s.params.get("weight_bytes", 0)) for s in unlowered)
    io = sum(arena.io_bytes(prog).values())
    memory = {"regions": targets.region_use(profile, weights, plan.size, io_bytes=io)}
    memory.update(arena_bytes=plan.size, liveness_lower_bound=plan.lower_bound, weights_bytes=weights, io_bytes=io)
    macs = sum(s["macs"] for s in steps)
    on_npu = [s for s in steps if s["unit"] == "npu"]
    summary = {
        "steps": len(steps), "npu_steps": len(on_npu), "cpu_steps": len(steps) - len(on_npu),
        "macs": macs, "npu_mac_share": round(sum(s["macs"] for s in on_npu) / macs, 4) if macs else 0.0,
        "estimated_us": round(1e6 * (seconds["npu"] + seconds["cpu"]), 1) if cost else None,
        "estimated_npu_us": round(1e6 * seconds["npu"], 1) if cost else None,
        "estimated_cpu_us": round(1e6 * seconds["cpu"], 1) if cost else None,
        "fits": all(r["fits"] for r in memory["regions"].values()),
        # nodes edgevio has no integer lowering for: compile refuses the model until they go
        "unlowered_steps": len(unlowered),
        "npu_target": any(r.unit == "npu" for r in table.values()),
        "int16_outputs": [n for n in prog.outputs if prog.tensors[n].dtype == "int16"],
    }
    return {"target": profile.name, "rounding": prog.rounding, "cost_model": cost, "summary": summary,
            "memory": memory, "steps": steps}


def render(report: dict[str, Any], model: str, top: int | None = None) -> str:
    """The human table: one line per step (every step, or top=N: the N of longest estimated
    time (most MACs without a cost model) in step order, or top=0: none), then memory and totals."""
    s, m = report["summary"], report["memory"]
    steps = report["steps"]
    if top is not None:
        order = sorted(range(len(steps)), key=lambda i: (-(steps[i]["us"] or 0.0), -steps[i]["macs"], i))
        keep = set(order[:top])
        shown = [st for i, st in enumerate(steps) if i in keep]
    else:
        shown = steps
    lines = [f"{model} on {report['target']}: {s['npu_steps']}/{s['steps']} steps on the NPU, "
             f"{s['npu_mac_share']:.1%} of {s['macs']:,} MACs"]
    if shown:
        lines.append(f"{'step':24s} {'op':10s} {'unit':4s} {'MACs':>10s} {'est. us':>9s}  why / notes")
    for st in shown:
        why = "; ".join(st["reasons"] + [f"(note) {n}" for n in st["notes"]])
        name = st["step"] if len(st["step"]) <= 24 else "..." + st["step"][-21:]
        us = f"{st['us']:>9.2f}" if st["us"] is not None else f"{'-':>9s}"
        lines.append(f"{name:24s} {st['op']:10s} {st['unit']:4s} {st['macs']:>10,} {us}  {why}".rstrip())
    if len(shown) < len(steps):
        lines.append(f"({len(steps) - len(shown)} of {len(steps)} steps not shown"
                     + (f"; these are the {len(shown)} of longest estimated time" if shown else "") + ")")
    if s["unlowered_steps"]:
        lines.append(f"{s['unlowered_steps']} step(s) have no integer lowering in edgevio (op 'cpu' above, in float on "
                     "the CPU where ST's tools would put them): edgevio compile refuses the model until they are replaced")
    if s.get("int16_outputs"):
        lines.append(f"int16 outputs ({len(s['int16_outputs'])}): {', '.join(s['int16_outputs'])}; the steps writing "
                     "them run on the CPU (2 bytes per element)")
    if s["estimated_us"] is None:
        lines.append("no latency estimate: the target profile has no [cost] section")
    else:
        fitted = (report.get("cost_model") or {}).get("fitted_to")
        lines.append(f"estimated latency {s['estimated_us']:.1f} us (NPU {s['estimated_npu_us']:.1f}, CPU {s['estimated_cpu_us']:.1f}; "
                     "first-order cost model, see the profile's [cost]"
                     + (f"; fitted to {fitted})" if fitted else ")"))
    lines.append(f"weights {m['weights_bytes']:,} B ({m['weights_bytes'] / 1024:.2f} KiB), activation arena {m['arena_bytes']:,} B "
                 f"({m['arena_bytes'] / 1024:.2f} KiB; liveness bound {m['liveness_lower_bound']:,} B), model I/O {m['io_bytes']:,} B")
    for kind, r in m["regions"].items():
        state = "fits" if r["fits"] else "DOES NOT FIT"
        use = f", {r['use']:.1%}" if r["use"] is not None else ""
        kept = f", {r['reserve']:,} B kept for code/data" if r.get("reserve") else ""
        lines.append(f"  {kind}: {r['bytes']:,} B in {r['region']} ({r['capacity']:,} B{kept}{use}): {state}")
    return "\n".join(lines)
