"""NPU-legalizing graph rewrites on float ONNX models (`edgevio rewrite`).

Each rule is a pattern and its replacement that computes the same function in float
(DESIGN section 2, "Rewrites are small rules"); `rewrite` applies the chosen rules and
reports every change and every match it had to skip, with the reason.

Rules:
- `matmul-to-mul-conv`: a MatMul of two runtime tensors (attention's Q K^T and P V), which
  the Neural-ART cannot run, becomes a broadcast Mul and a grouped 1x1 Conv with a constant
  all-ones kernel that sums over the shared dimension (REFERENCE.md section 3):
      out[h, m, n] = sum_k A[h, m, k] B[h, k, n]
      P[h*K + k, m, n] = A[h, m, k] * B[h, k, n]       (1, H*K, M, N)
      out = Conv(P, ones(H, K, 1, 1), group=H)          (1, H, M, N)
  The NPU broadcasts one Mul operand only (target_profiles/stm32n6-npu.toml), so the
  smaller side is first materialized by a Concat of copies. The cost is memory: P and the
  materialized operand have H*K*M*N elements each. In int8 each product is rounded before
  the sum, unlike an int32-accumulated MatMul: the quantizer's SQNR report measures it.
- `fold-transposes`: Transpose of a Transpose (the first read by nothing else) becomes one
  Transpose, or nothing when the two cancel (as the Transpose feeding attention's Q K^T
  and the rule above's own do).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import onnx
from onnx import helper

from edgevio.errors import UserError
from edgevio.onnxutil import attr, node_label, static_shapes
from edgevio.quant.prepare import _Graph, _topo_sort, remove_dead


@dataclass
class Change:
    rule: str
    node: str
    applied: bool
    detail: str


class _Context:
    """The graph being rewritten, its static shapes, and fresh-name bookkeeping."""

    def __init__(self, g: _Graph, shapes: dict[str, tuple[int, ...]]):
        self.g = g
        self.shapes = shapes
        self.names = {o for n in g.nodes for o in n.output} | set(g.inits) | {i.name for i in g.model.graph.input}

    def fresh(self, base: str) -> str:
        name, k = base, 1
        while name in self.names:
            name, k = f"{base}_{k}", k + 1
        self.names.add(name)
        return name

    def const(self, base: str, value: np.ndarray) -> str:
        name = self.fresh(base)
        self.g.inits[name] = value
        return name

    def is_const(self, name: str) -> bool:
        return name in self.g.inits


def _matmul_to_mul_conv(ctx: _Context, node: onnx.NodeProto) -> Change | None:
    if node.op_type != "MatMul" or any(ctx.is_const(i) for i in node.input):
        return None  # a constant operand is a fully connected layer: quantize handles it
    rule, label = "matmul-to-mul-conv", node_label(node)
    a, b = node.input
    y = node.output[0]
    sa, sb, sy = ctx.shapes.get(a), ctx.shapes.get(b), ctx.shapes.get(y)
    if sa is None or sb is None or sy is None:
        return Change(rule, label, False, "skipped: an operand has no static shape")
    if not (2 <= len(sa) <= 4 and 2 <= len(sb) <= 4):
        return Change(rule, label, False, f"skipped: operand ranks {len(sa)} and {len(sb)} (2 to 4 supported)")
    (m, k), (k2, n) = sa[-2:], sb[-2:]
    lead_a, lead_b = sa[:-2], sb[:-2]
    if k != k2 or math.prod(lead_a) != math.prod(lead_b) or (lead_a and lead_b and lead_a != lead_b):
        return Change(rule, label, False, f"skipped: leading dimensions {sa} x {sb} broadcast (not supported)")
    h = math.prod(lead_a) if lead_a else math.prod(lead_b)
    base = (node.name or "matmul").strip("/").replace("/", "_")
    nodes = []

    def add(op, inputs, suffix, **attrs):
        out = ctx.fresh(f"{base}_{suffix}")
        nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def shape(*dims):
        return ctx.const(f"{base}_shape", np.array(dims, dtype=np.int64))

    # A (.., M, K) -> (1, H, M, K) -> (1, H, K, M) -> (1, H*K, M, 1)
    a4 = a if tuple(sa) == (1, h, m, k) else add("Reshape", [a, shape(1, h, m, k)], "a4")
    at = add("Transpose", [a4], "at", perm=[0, 1, 3, 2])
    ap = add("Reshape", [at, shape(1, h * k, m, 1)], "a")
    # B (.., K, N) -> (1, H*K, 1, N)
    bp = add("Reshape", [b, shape(1, h * k, 1, n)], "b")
    # one Mul operand full size: the NPU broadcasts one side only
    if m > 1 and n > 1:
        if n <= m:
            ap = add("Concat", [ap] * n, "a_full", axis=3)
        else:
            bp = add("Concat", [bp] * m, "b_full", axis=2)
    prod = add("Mul", [ap, bp], "products")
    ones = ctx.const(f"{base}_ones", np.ones((h, k, 1, 1), dtype=np.float32))
    summed = add("Conv", [prod, ones], "sum", group=h, kernel_shape=[1, 1])
    nodes.append(helper.make_node("Reshape", [summed, shape(*sy)], [y], name=ctx.fresh(f"{base}_out")))
    i = ctx.g.nodes.index(node)
    ctx.g.nodes[i:i + 1] = nodes
    ctx.shapes.update({prod: (1, h * k, m, n), summed: (1, h, m, n)})
    return Change(rule, label, True,
                  f"{tuple(sa)} x {tuple(sb)}: Mul of (1, {h * k}, {m}, {n}) products, grouped 1x1 Conv "
                  f"(group {h}) summing {k} each; {h * k * m * n} elements per intermediate")


def _fold_transposes(ctx: _Context, node: onnx.NodeProto) -> Change | None:
    if node.op_type != "Transpose":
        return None
    inner = ctx.g.producer(node.input[0])
    if inner is None or inner.op_type != "Transpose" or len(ctx.g.consumers(inner.output[0])) != 1 \
            or inner.output[0] in ctx.g.outputs:
        return None
    rank = len(ctx.shapes.get(inner.input[0], ()))
    p1 = list(attr(inner, "perm", list(range(rank))[::-1]))
    p2 = list(attr(node, "perm", list(range(rank))[::-1]))
    if not p1 or len(p1) != len(p2):
        return None
    combined = [p1[j] for j in p2]
    rule, label = "fold-transposes", f"{node_label(inner)} + {node_label(node)}"
    src, dst = inner.input[0], node.output[0]
    ctx.g.nodes.remove(inner)
    if combined == list(range(len(combined))):
        i = ctx.g.nodes.index(node)
        if dst in ctx.g.outputs:
            ctx.g.nodes[i] = helper.make_node("Identity", [src], [dst], name=node.name)
        else:
            ctx.g.nodes.remove(node)
            ctx.g.rename_input(dst, src)
        return Change(rule, label, True, f"perm {p1} then {p2} cancel: removed")
    del node.attribute[:]
    node.attribute.append(helper.make_attribute("perm", combined))
    node.input[0] = src
    return Change(rule, label, True, f"perm {p1} then {p2}: one Transpose, perm {combined}")


# applied in this order, each to a fixed point
RULES = {
    "matmul-to-mul-conv": _matmul_to_mul_conv,
    "fold-transposes": _fold_transposes,
}


def rewrite(model: onnx.ModelProto, rules: list[str] | None = None,
            source: str = "model") -> tuple[onnx.ModelProto, list[Change]]:
    """The model with `rules` (default: all, in RULES order) applied, and what changed."""
    chosen = list(RULES) if rules is None else list(rules)
    unknown = [r for r in chosen if r not in RULES]
    if unknown:
        raise UserError(f"unknown rewrite rule {unknown[0]!r} (known: {', '.join(RULES)}).")
    inferred = onnx.shape_inference.infer_shapes(model, strict_mode=False, data_prop=True)
    g = _Graph(inferred)
    _topo_sort(g)
    ctx = _Context(g, static_shapes(inferred))
    changes: list[Change] = []
    for name in RULES:
        if name not in chosen:
            continue
        seen: set[str] = set()
        progress = True
        while progress:
            progress = False
            for node in list(g.nodes):
                if node not in g.nodes:
                    continue
                change = RULES[name](ctx, node)
                if change is None:
                    continue
                if change.applied:
                    changes.append(change)
                    progress = True
                    break
                if change.node not in seen:  # a skip is reported once
                    seen.add(change.node)
                    changes.append(change)
    remove_dead(g)
    _topo_sort(g)
    out = g.build()
    try:
        out = onnx.shape_inference.infer_shapes(out, strict_mode=True, data_prop=True)
        onnx.checker.check_model(out)
    except Exception as exc:  # a rule built an invalid graph: a bug, reported plainly
        raise RuntimeError(f"{source}: the rewritten graph is invalid ({exc})") from exc
    return out, changes


def changes_json(changes: list[Change]) -> list[dict]:
    return [asdict(c) for c in changes]


def dynamic_matmuls(model: onnx.ModelProto) -> list[str]:
    """MatMul nodes whose operands are both computed at run time."""
    consts = {i.name for i in model.graph.initializer}
    consts |= {o for n in model.graph.node if n.op_type == "Constant" for o in n.output}
    return [node_label(n) for n in model.graph.node
            if n.op_type == "MatMul" and not any(i in consts for i in n.input)]


def _random_feeds(model: onnx.ModelProto, samples: int, seed: int) -> dict[str, np.ndarray]:
    from edgevio.onnxutil import graph_inputs

    shapes = static_shapes(model)
    rng = np.random.default_rng(seed)
    feeds = {}
    for vi in graph_inputs(model):
        shape = shapes.get(vi.name)
        if shape is None:
            raise UserError(f"input {vi.name!r} has no static shape; export with static shapes (batch 1).")
        feeds[vi.name] = rng.standard_normal((samples,) + tuple(shape[1:])).astype(np.float32)
    return feeds


def equivalence(before: onnx.ModelProto, after: onnx.ModelProto, samples: int = 16, seed: int = 0) -> dict:
    """onnxruntime on both models with the same random inputs: the largest |difference| per
    output, and that relative to the output's largest magnitude."""
    from edgevio.infer import run_onnxruntime

    feeds = _random_feeds(before, samples, seed)
    ref, got = run_onnxruntime(before, feeds), run_onnxruntime(after, feeds)
    out = {}
    for k, r in ref.items():
        diff = float(np.max(np.abs(r.astype(np.float64) - got[k].astype(np.float64)))) if r.size else 0.0
        scale = float(np.max(np.abs(r))) if r.size else 0.0
        out[k] = {"max_abs_diff": diff, "max_abs_output": scale, "relative": diff / scale if scale else diff}
    return out


def rewrite_file(model_path, output, rules: list[str] | None = None, verify: bool = True,
                 rtol: float = 1e-4) -> dict:
    """`edgevio rewrite` as a function: read, rewrite, check equivalence in onnxruntime,
    write atomically (nothing is written if the check fails). Returns the report."""
    from edgevio import fileio
    from edgevio.errors import CheckFailed
    from edgevio.onnxutil import load_model

    fileio.check_writable(output)
    model = load_model(model_path, "model")
    new, changes = rewrite(model, rules, source=str(model_path))
    report = {
        "model": str(model_path), "output": str(output), "rules": list(RULES) if rules is None else list(rules),
        "changes": changes_json(changes), "applied": sum(c.applied for c in changes),
        "skipped": sum(not c.applied for c in changes),
        "dynamic_matmuls_before": dynamic_matmuls(model), "dynamic_matmuls_after": dynamic_matmuls(new),
        "nodes_before": len(model.graph.node), "nodes_after": len(new.graph.node),
    }
    if verify:
        report["equivalence"] = eq = equivalence(model, new)
        worst = max((v["relative"] for v in eq.values()), default=0.0)
        report["max_relative_diff"] = worst
        if worst > rtol:
            raise CheckFailed(f"{model_path}: the rewritten model differs from the original in onnxruntime by "
                              f"{worst:.3g} of the output's magnitude (tolerance {rtol:g}); nothing written.")
    fileio.write_bytes(output, new.SerializeToString())
    return report


def render(report: dict) -> str:
    lines = [f"rewrote {report['model']} -> {report['output']}: {report['applied']} change(s), "
             f"{report['skipped']} skipped; nodes {report['nodes_before']} -> {report['nodes_after']}"]
    for c in report["changes"]:
        lines.append(f"  {'applied' if c['applied'] else 'skipped'} {c['rule']}: {c['node']}: {c['detail']}")
    before, after = report["dynamic_matmuls_before"], report["dynamic_matmuls_after"]
    lines.append(f"  MatMuls of two runtime tensors: {len(before)} -> {len(after)}"
                 + (f" (left: {', '.join(after)})" if after else ""))
    if "max_relative_diff" in report:
        worst = max(report["equivalence"].values(), key=lambda v: v["relative"], default=None)
        lines.append(f"  onnxruntime equivalence on 16 random inputs: max abs diff "
                     f"{worst['max_abs_diff'] if worst else 0:.3g}, {report['max_relative_diff']:.2g} of the output's magnitude")
    return "\n".join(lines)
