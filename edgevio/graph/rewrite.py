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
- `lstm-unroll`: a one-direction LSTM of static length T (batch 1, constant weights and
  initial states, default activations), which the NPU does not have and edgevio cannot
  lower, becomes one 1x1 Conv projecting every step's input at once, then per step a Slice
  of that projection, a Gemm of the previous hidden state, Split into the i, o, f, c gates,
  Sigmoid x3, Tanh x2, Mul x3 and Add (ONNX's LSTM equations). Every MAC is then an NPU op;
  the slices are data movement the profile leaves on the CPU, and each step costs the
  NPU's per-step overhead (measure with `edgevio check`). The lowering stores the shared
  recurrent weights once.
- `gather-to-slice`: Gather of one constant index becomes Slice + Squeeze.
- `fold-transposes`: Transpose of a Transpose (the first read by nothing else) becomes one
  Transpose, or nothing when the two cancel (as the Transpose feeding attention's Q K^T
  and the rule above's own do).

Constant subgraphs (shape arithmetic, an LSTM's zero initial state built from Shape and
Expand) are folded first.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import onnx
from onnx import helper

from edgevio.errors import UserError
from edgevio.onnxutil import attr, node_label, static_shapes
from edgevio.quant.prepare import _Graph, _topo_sort, fold_constants, remove_dead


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


def _const_array(ctx: _Context, name: str) -> np.ndarray | None:
    return None if not name else ctx.g.inits.get(name)


def _lstm_unroll(ctx: _Context, node: onnx.NodeProto) -> Change | None:
    """A one-direction LSTM of static length T, batch 1, constant weights, becomes T steps of
    Conv/Gemm, Split, Sigmoid, Tanh, Mul and Add (ONNX LSTM semantics, gates i, o, f, c)."""
    if node.op_type != "LSTM":
        return None
    rule, label = "lstm-unroll", node_label(node)
    ins = list(node.input) + [""] * (8 - len(node.input))
    x, w_name, r_name, b_name, seq_lens, h0_name, c0_name, p_name = ins[:8]
    sx = ctx.shapes.get(x)
    direction = attr(node, "direction", b"forward")
    direction = direction.decode() if isinstance(direction, bytes) else direction
    acts = [a.decode() if isinstance(a, bytes) else a for a in attr(node, "activations", [])]
    why = None
    if sx is None or len(sx) != 3:
        why = "the input has no static (T, batch, input) shape"
    elif sx[1] != 1:
        why = f"batch {sx[1]} (batch 1 supported)"
    elif direction not in ("forward", "reverse"):
        why = f"direction {direction} (forward and reverse supported)"
    elif int(attr(node, "layout", 0)) != 0 or attr(node, "clip") is not None or int(attr(node, "input_forget", 0)):
        why = "layout, clip or input_forget set"
    elif acts and [a.lower() for a in acts] != ["sigmoid", "tanh", "tanh"]:
        why = f"activations {acts} (the default Sigmoid, Tanh, Tanh supported)"
    elif seq_lens or p_name:
        why = "sequence_lens or peepholes given"
    elif any(_const_array(ctx, n) is None for n in (w_name, r_name)) or (b_name and _const_array(ctx, b_name) is None) \
            or any(n and _const_array(ctx, n) is None for n in (h0_name, c0_name)):
        why = "weights, bias or initial states computed at run time"
    if why:
        return Change(rule, label, False, f"skipped: {why}")
    t_len, _, n_in = sx
    w = _const_array(ctx, w_name)[0].astype(np.float32)   # (4H, I)
    r = _const_array(ctx, r_name)[0].astype(np.float32)   # (4H, H)
    hid = r.shape[1]
    b = _const_array(ctx, b_name)[0].astype(np.float32) if b_name else np.zeros(8 * hid, np.float32)
    h0 = _const_array(ctx, h0_name)
    c0 = _const_array(ctx, c0_name)
    h0 = None if h0 is None or not np.any(h0) else h0.reshape(1, hid).astype(np.float32)
    c0 = None if c0 is None or not np.any(c0) else c0.reshape(1, hid).astype(np.float32)
    base = (node.name or "lstm").strip("/").replace("/", "_")
    nodes: list[onnx.NodeProto] = []

    def add(op, inputs, suffix, n_out=1, **attrs):
        outs = [ctx.fresh(f"{base}_{suffix}" + (f"_{k}" if n_out > 1 else "")) for k in range(n_out)]
        nodes.append(helper.make_node(op, inputs, outs, name=outs[0], **attrs))
        return outs if n_out > 1 else outs[0]

    # the input projection of every step at once: a 1x1 Conv over time, (1, I, T) -> (1, 4H, T)
    xt = add("Transpose", [x], "x_nct", perm=[1, 2, 0])
    xp = add("Conv", [xt, ctx.const(f"{base}_W", w.reshape(4 * hid, n_in, 1)), ctx.const(f"{base}_B", b[:4 * hid] + b[4 * hid:])],
             "x_proj", kernel_shape=[1])
    r_t = ctx.const(f"{base}_R", r)
    split = ctx.const(f"{base}_split", np.full(4, hid, dtype=np.int64))
    h, c = (ctx.const(f"{base}_h0", h0) if h0 is not None else None), (ctx.const(f"{base}_c0", c0) if c0 is not None else None)
    order = range(t_len) if direction == "forward" else range(t_len - 1, -1, -1)
    hs: dict[int, str] = {}
    for t in order:
        s = f"t{t}"
        g = add("Slice", [xp, ctx.const(f"{base}_st", np.array([t], np.int64)), ctx.const(f"{base}_en", np.array([t + 1], np.int64)),
                          ctx.const(f"{base}_ax", np.array([2], np.int64))], f"{s}_xp")
        g = add("Reshape", [g, ctx.const(f"{base}_shape", np.array([1, 4 * hid], np.int64))], f"{s}_xp2")
        if h is not None:
            g = add("Add", [g, add("Gemm", [h, r_t], f"{s}_hr", transB=1)], f"{s}_gates")
        gi, go, gf, gc = add("Split", [g, split], f"{s}_gate", n_out=4, axis=1)
        i_t, o_t, f_t = (add("Sigmoid", [v], f"{s}_{k}") for v, k in ((gi, "i"), (go, "o"), (gf, "f")))
        cand = add("Tanh", [gc], f"{s}_cand")
        ic = add("Mul", [i_t, cand], f"{s}_ic")
        c = ic if c is None else add("Add", [add("Mul", [f_t, c], f"{s}_fc"), ic], f"{s}_c")
        h = add("Mul", [o_t, add("Tanh", [c], f"{s}_tanh_c")], f"{s}_h")
        hs[t] = h
    outs = list(node.output) + [""] * (3 - len(node.output))
    y, y_h, y_c = outs[:3]
    shape4 = ctx.const(f"{base}_shape", np.array([1, 1, 1, hid], np.int64))
    if y:
        steps = [add("Reshape", [hs[t], shape4], f"t{t}_y") for t in range(t_len)]
        nodes.append(helper.make_node("Concat", steps, [y], name=ctx.fresh(f"{base}_Y"), axis=0))
    shape3 = ctx.const(f"{base}_shape", np.array([1, 1, hid], np.int64))
    if y_h:
        nodes.append(helper.make_node("Reshape", [h, shape3], [y_h], name=ctx.fresh(f"{base}_Y_h")))
    if y_c:
        nodes.append(helper.make_node("Reshape", [c, shape3], [y_c], name=ctx.fresh(f"{base}_Y_c")))
    i = ctx.g.nodes.index(node)
    ctx.g.nodes[i:i + 1] = nodes
    return Change(rule, label, True, f"{direction}, T={t_len}, hidden {hid}: {len(nodes)} nodes "
                  f"(one input-projection Conv, then per step Gemm, Split, Sigmoid x3, Tanh x2, Mul x3, Add)")


def _gather_to_slice(ctx: _Context, node: onnx.NodeProto) -> Change | None:
    """Gather of one constant index: Slice of that position, then Squeeze of the axis."""
    if node.op_type != "Gather" or not ctx.is_const(node.input[1]):
        return None
    idx = np.asarray(ctx.g.inits[node.input[1]])
    data_shape = ctx.shapes.get(node.input[0])
    if idx.ndim != 0 or data_shape is None:
        return Change("gather-to-slice", node_label(node), False, "skipped: the index is not one constant scalar")
    axis = int(attr(node, "axis", 0)) % len(data_shape)
    k = int(idx) % data_shape[axis]
    base = (node.name or "gather").strip("/").replace("/", "_")
    sl = ctx.fresh(f"{base}_slice")
    nodes = [helper.make_node("Slice", [node.input[0], ctx.const(f"{base}_st", np.array([k], np.int64)),
                                        ctx.const(f"{base}_en", np.array([k + 1], np.int64)),
                                        ctx.const(f"{base}_ax", np.array([axis], np.int64))], [sl], name=sl),
             helper.make_node("Squeeze", [sl, ctx.const(f"{base}_axes", np.array([axis], np.int64))], [node.output[0]],
                              name=ctx.fresh(f"{base}_squeeze"))]
    i = ctx.g.nodes.index(node)
    ctx.g.nodes[i:i + 1] = nodes
    return Change("gather-to-slice", node_label(node), True, f"index {k} of axis {axis}: Slice + Squeeze")


# applied in this order, each to a fixed point
RULES = {
    "lstm-unroll": _lstm_unroll,
    "matmul-to-mul-conv": _matmul_to_mul_conv,
    "gather-to-slice": _gather_to_slice,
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
    fold_constants(g)  # shape arithmetic (an LSTM's zero initial state from Shape/Expand) -> constants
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
