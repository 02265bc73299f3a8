"""Which nodes int8 can carry, the quantization parameters of every tensor, and the QDQ graph.

Scheme (what ST Edge AI Core asks for the Neural-ART): symmetric int8 weights per output
channel (levels -127..127, zero point 0), asymmetric int8 activations per tensor, int32
biases with scale s_x * s_w[c]. Rules that keep the integer program cheap and exact:
- data movement and max-type ops (Reshape, Transpose, MaxPool, ...) reuse their input's
  scale and zero point, so they need no requantization;
- a Relu/Clip right after Conv/Gemm/Add/Sub/Mul gives its range to that op's output, so the
  lowering folds it into the op's clamp;
- Softmax, Sigmoid and Tanh outputs use their calibrated range like any other tensor (not
  TFLite's fixed 1/256 grid): measured better SQNR where outputs stay far from 1 (README).
- output_bits 16 (int16_tensors): each graph output, and the tensors its producers write
  through pure data movement (Reshape/Flatten/Squeeze/Unsqueeze/Concat), is int16, symmetric
  (zero point 0, as TFLite's int16 activations), when those producers are Conv/Gemm/MatMul/
  Add/Sub/Mul the lowering accepts (wide_producer_refusal); their inputs stay int8. At opset < 21 standard QuantizeLinear has no int16,
  so these pairs are com.microsoft QuantizeLinear/DequantizeLinear, as onnxruntime's own
  quantizer writes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import helper, numpy_helper

from edgevio.errors import UserError
from edgevio.onnxutil import attr, attr_str, graph_inputs, node_label, producers_consumers

ELEMENTWISE_UNARY = {"Relu", "Clip", "LeakyRelu", "HardSwish", "HardSigmoid", "Sigmoid", "Tanh", "Elu", "Gelu",
                     "Softplus", "Exp", "Neg", "Abs", "Sign"}
SAME_QPARAMS = {"MaxPool", "GlobalMaxPool", "ReduceMax", "Reshape", "Flatten", "Squeeze", "Unsqueeze", "Transpose",
                "Slice", "Split", "Pad", "Identity"}
BINARY = {"Add", "Sub", "Mul"}
FUSABLE_PRODUCERS = {"Conv", "Gemm", "MatMul", "Add", "Sub", "Mul"}
WIDE_PRODUCERS = {"Conv", "Gemm", "MatMul", "Add", "Sub", "Mul"}  # the steps with an int16-output kernel
WIDE_MOVES = {"Reshape", "Flatten", "Squeeze", "Unsqueeze", "Identity"}
MS_DOMAIN = "com.microsoft"
INT32_MAX = 2**31 - 1
BIAS_LIMIT = 2.0**30  # a quantized bias is kept below this, leaving headroom for the accumulation


def _digest(a: np.ndarray) -> str:
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()[:8]


@dataclass
class QParams:
    scale: float
    zero_point: int


def _check_scale(scale, what: str) -> None:
    """No scale written may be 0, negative, inf or NaN: every later stage divides by it."""
    s = np.asarray(scale, dtype=np.float64)
    if not np.all(np.isfinite(s) & (s > 0)):
        bad = s[~(np.isfinite(s) & (s > 0))].reshape(-1)[0]
        raise UserError(f"{what} gets the quantization scale {bad:g}, which is not a finite positive number "
                        "(float32 over- or underflows at this magnitude).")


def qparams_from_range(lo: float, hi: float, what: str = "an activation") -> QParams:
    """Asymmetric int8: the interval always contains 0 so that zero is exact (padding, Relu)."""
    lo, hi = min(float(lo), 0.0), max(float(hi), 0.0)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise UserError(f"{what} has the non-finite range [{lo:g}, {hi:g}], which no int8 scale can cover.")
    if hi - lo < 1e-12:
        hi = lo + 1e-6
    scale = float(np.float32((hi - lo) / 255.0))
    _check_scale(scale, what)
    zp = int(np.clip(np.rint(-128.0 - lo / scale), -128, 127))
    return QParams(scale, zp)


def qparams16_from_range(lo: float, hi: float, what: str = "an activation") -> QParams:
    """Symmetric int16 (zero point 0, levels -32767..32767), TFLite's int16 activations."""
    amax = max(abs(float(lo)), abs(float(hi)))
    if not np.isfinite(amax):
        raise UserError(f"{what} has the non-finite range [{lo:g}, {hi:g}], which no int16 scale can cover.")
    scale = float(np.float32(max(amax, 1e-9) / 32767.0))
    _check_scale(scale, what)
    return QParams(scale, 0)


def wide_producer_refusal(node: onnx.NodeProto, consts: dict) -> str | None:
    """Why edgevio's lowering (lower/from_qdq.py op_Conv, op_Gemm, op_MatMul) refuses this
    WIDE_PRODUCERS node whatever its quantization, or None: such a node becomes a CPU step,
    which has no int16 output, so its output stays int8. Keep in step with those handlers."""
    op = node.op_type
    runtime = lambda i: len(node.input) <= i or node.input[i] not in consts  # noqa: E731
    if op == "Gemm":
        if attr(node, "transA", 0):
            return "transA=1 is not supported"
        if runtime(1):
            return "a Gemm of two runtime tensors"
        alpha, beta = float(attr(node, "alpha", 1.0)), float(attr(node, "beta", 1.0))
        if alpha != 1.0 or (beta != 1.0 and len(node.input) > 2 and node.input[2]):
            return f"alpha={alpha}, beta={beta} are not supported"
    if op == "MatMul":
        w = consts.get(node.input[1])
        if w is None or len(getattr(w, "dims", ())) != 2:
            return "a MatMul between two runtime tensors"
    if op == "Conv":
        w = consts.get(node.input[1])
        if w is None:
            return "a Conv with runtime weights"
        spatial = len(getattr(w, "dims", ())) - 2
        if spatial not in (1, 2):
            return f"{spatial}-D convolution is not supported"
        if attr_str(node, "auto_pad", "NOTSET") not in ("NOTSET", "VALID", "SAME_UPPER", "SAME_LOWER"):
            return f"auto_pad {attr_str(node, 'auto_pad', 'NOTSET')} is not supported"
    return None


def int16_tensors(model: onnx.ModelProto, carried: dict[str, bool], qparams: dict[str, QParams]
                  ) -> tuple[list[str], dict[str, str]]:
    """The tensors output_bits 16 makes int16 (in graph order), and for each graph output left
    int8 the reason. A tensor is widened only when the int16 chain is its only reader."""
    producer, consumers = producers_consumers(model)
    outputs = {o.name for o in model.graph.output}
    consts = {i.name: i for i in model.graph.initializer}
    consts.update({n.output[0]: attr(n, "value", None) for n in model.graph.node if n.op_type == "Constant"})
    wide: set[str] = set()

    def widen(t: str) -> str | None:
        node = producer.get(t)
        if t not in qparams or node is None or not carried.get(node.name):
            return "it is not an int8 tensor of the integer program"
        op = node.op_type
        if op in WIDE_PRODUCERS:
            why = wide_producer_refusal(node, consts)
            if why is not None:
                return f"its producer {node.name} ({op}) has no integer lowering: {why}"
            wide.add(t)
            return None
        sole = lambda x: x not in outputs and len(consumers.get(x, [])) == 1  # noqa: E731
        if op in WIDE_MOVES:
            why = widen(node.input[0]) if sole(node.input[0]) else "its input has other readers"
            if why is None:
                wide.add(t)
            return why
        if op == "Concat":  # inputs it cannot widen stay int8: concat requantizes them to int16
            for x in node.input:
                if x in qparams and sole(x):
                    widen(x)
            wide.add(t)
            return None
        return f"its producer {node.name} ({op}) has no int16-output kernel"

    kept: dict[str, str] = {}
    for o in model.graph.output:
        why = "it is also read inside the graph" if consumers.get(o.name) else widen(o.name)
        if why is not None:
            kept[o.name] = why
    order = [o for n in model.graph.node for o in n.output if o in wide]
    return order, kept


def why_not_quantizable(node: onnx.NodeProto, consts: dict[str, np.ndarray], shapes) -> str | None:
    """None if int8 can carry this node; else the reason it stays float (for the report)."""
    op = node.op_type
    if op == "Conv":
        if node.input[1] not in consts:
            return "Conv weights are not constant"
        return None if consts[node.input[1]].ndim in (3, 4) else "only 1-D and 2-D convolutions are quantized"
    if op == "Gemm":
        if node.input[1] not in consts:
            return "Gemm of two runtime tensors (runs in float on the CPU; convolutional self-attention, as in seed000_csa, avoids it)"
        if attr(node, "transA", 0):
            return "Gemm with transA=1"
        return None
    if op == "MatMul":
        if node.input[1] in consts and consts[node.input[1]].ndim == 2:
            return None
        return "MatMul between two runtime tensors (attention's QK^T or PV: runs in float on the CPU; `edgevio rewrite` on the float model turns it into a Mul and a 1x1 Conv: rule matmul-to-mul-conv)"
    if op in BINARY or op == "Concat":
        return None
    if op in ELEMENTWISE_UNARY or op in ("AveragePool", "GlobalAveragePool", "MaxPool", "GlobalMaxPool"):
        if op in ("AveragePool", "MaxPool") and attr(node, "ceil_mode", 0):
            return f"{op} with ceil_mode=1"
        if op == "MaxPool" and len(node.output) > 1 and node.output[1]:
            return "MaxPool with an indices output"
        return None
    if op == "Softmax":
        rank = len(shapes.get(node.input[0], ()))
        axis = attr(node, "axis", -1)
        return None if rank and axis % rank == rank - 1 else "Softmax over an axis other than the last"
    if op in ("ReduceMean", "ReduceMax"):
        return None
    if op == "LayerNormalization":
        rank = len(shapes.get(node.input[0], ()))
        if not rank or int(attr(node, "axis", -1)) % rank != rank - 1:
            return "LayerNormalization over more than the last axis"
        if any(i and i not in consts for i in node.input[1:]):
            return "LayerNormalization with a scale or bias computed at run time"
        return None
    if op in SAME_QPARAMS:
        if op == "Pad" and attr_str(node, "mode", "constant") != "constant":
            return "Pad in a non-constant mode"
        return None
    from edgevio.graph.rewrite import rewrite_hint

    return f"{op} has no int8 kernel in edgevio{rewrite_hint(op)}"


def weight_scale(w: np.ndarray, axis: int, per_tensor: bool, min_scale: np.ndarray | None = None,
                 name: str = "") -> np.ndarray:
    """Symmetric int8 weight scale (float32, one per output channel unless `per_tensor`).
    `min_scale` (per channel) keeps the int32 bias representable: a channel of tiny weights
    next to a large bias gets a coarser weight scale, as onnxruntime's quantizer does,
    instead of an overflowing bias."""
    if not np.all(np.isfinite(w)):
        raise UserError(f"weight {name!r} contains NaN or infinite values; int8 cannot represent them.")
    if per_tensor:
        amax = np.array([np.abs(w).max()], dtype=np.float64)
    else:
        amax = np.abs(np.moveaxis(w, axis, 0).reshape(w.shape[axis], -1)).max(axis=1).astype(np.float64)
    scale = np.where(amax > 0, amax / 127.0, 1.0)
    if min_scale is not None:
        scale = np.maximum(scale, np.max(min_scale) if per_tensor else min_scale)
    scale = scale.astype(np.float32)
    _check_scale(scale, f"weight {name!r}")
    return scale


def scale_shape(w: np.ndarray, axis: int, per_tensor: bool) -> list[int]:
    """The shape that broadcasts a weight scale over the weight."""
    shape = [1] * w.ndim
    if not per_tensor:
        shape[axis] = -1
    return shape


def round_weight(w: np.ndarray, scale: np.ndarray, axis: int, per_tensor: bool) -> np.ndarray:
    """Round-to-nearest int8 levels -127..127."""
    return np.clip(np.rint(w / scale.reshape(scale_shape(w, axis, per_tensor))), -127, 127).astype(np.int8)


class QDQBuilder:
    """Inserts QuantizeLinear/DequantizeLinear pairs and quantized constants into a float model."""

    def __init__(self, model: onnx.ModelProto, consts: dict[str, np.ndarray], per_tensor_weights: bool,
                 fixed: dict[str, tuple[np.ndarray, np.ndarray]] | None = None, wide: set[str] | None = None):
        self.model = model
        self.wide = wide or set()  # activations quantized to int16 (com.microsoft Q/DQ)
        self.consts = consts
        self.per_tensor = per_tensor_weights
        self.fixed = fixed or {}
        self.new_inits: dict[str, np.ndarray] = {}
        self.nodes: list[onnx.NodeProto] = []

    # weights and biases ----------------------------------------------------------------------
    def quantize_weight(self, name: str, axis: int, min_scale: np.ndarray | None = None) -> tuple[str, np.ndarray]:
        """Symmetric int8 weights, rounded to nearest unless `fixed` holds this weight's
        learned rounding (AdaRound: its own scale and int8 levels)."""
        w = np.asarray(self.consts[name], dtype=np.float32)
        if name in self.fixed:
            scale, q = self.fixed[name]
        else:
            scale = weight_scale(w, axis, self.per_tensor, min_scale, name)
            q = None
        key = name if min_scale is None else f"{name}_{_digest(scale)}"
        qname, out = key + "_quantized", key + "_dequantized"
        if qname not in self.new_inits:  # shared weights are quantized once
            if q is None:
                q = round_weight(w, scale, axis, self.per_tensor)
            self.new_inits[qname] = q
            self._dq(qname, out, scale, np.zeros_like(scale, dtype=np.int8), None if self.per_tensor else axis, key + "_DequantizeLinear")
        return out, scale

    def quantize_bias(self, name: str, s_x: float, s_w: np.ndarray, node) -> str:
        b = np.asarray(self.consts[name], dtype=np.float64).reshape(-1)
        scale = (np.float32(s_x) * s_w.astype(np.float32)).astype(np.float32)
        scale = np.broadcast_to(scale, b.shape).astype(np.float32)
        if not np.all(np.isfinite(b)):
            raise UserError(f"{node_label(node)}: bias {name!r} contains NaN or infinite values; int32 cannot represent them.")
        _check_scale(scale, f"{node_label(node)}: bias {name!r}")
        q = np.rint(b / scale.astype(np.float64))
        if np.any(np.abs(q) > INT32_MAX):
            raise UserError(f"{node_label(node)}: bias does not fit int32 in the accumulator scale s_x*s_w; the input range is too narrow for this bias.")
        # the int32 bias depends on the input scale: one per consumer node
        key = f"{name}_{node.name}" if node.name else f"{name}_{_digest(scale)}"
        qname, out = key + "_quantized", key + "_dequantized"
        if qname not in self.new_inits:
            self.new_inits[qname] = q.astype(np.int32)
            self._dq(qname, out, scale, np.zeros_like(scale, dtype=np.int32), 0 if scale.size > 1 else None, key + "_DequantizeLinear")
        return out

    def quantize_const_operand(self, name: str) -> str:
        """A constant operand of Add/Sub/Mul/Concat: per-tensor asymmetric int8."""
        c = np.asarray(self.consts[name], dtype=np.float32)
        qp = qparams_from_range(float(c.min()), float(c.max()), what=f"constant {name!r}")
        q = np.clip(np.rint(c / np.float32(qp.scale)) + qp.zero_point, -128, 127).astype(np.int8)
        qname, out = name + "_quantized", name + "_dequantized"
        if qname not in self.new_inits:
            self.new_inits[qname] = q
            self._dq(qname, out, np.array(qp.scale, np.float32), np.array(qp.zero_point, np.int8), None, name + "_DequantizeLinear")
        return out

    def _dq(self, src: str, out: str, scale: np.ndarray, zp: np.ndarray, axis: int | None, name: str) -> None:
        sname, zname = src + "_scale", src + "_zero_point"
        self.new_inits[sname] = np.asarray(scale, dtype=np.float32).reshape(-1) if axis is not None else np.asarray(scale, dtype=np.float32).reshape(())
        self.new_inits[zname] = np.asarray(zp).reshape(-1) if axis is not None else np.asarray(zp).reshape(())
        kwargs = {"axis": axis} if axis is not None else {}
        self.nodes.append(helper.make_node("DequantizeLinear", [src, sname, zname], [out], name=name, **kwargs))

    # activations -----------------------------------------------------------------------------
    def activation_pair(self, tensor: str, qp: QParams, source: str) -> tuple[list[onnx.NodeProto], str, str]:
        """Q(source) -> tensor_quantized -> DQ -> returns the DQ output name for consumers."""
        sname, zname = tensor + "_scale", tensor + "_zero_point"
        wide = tensor in self.wide
        self.new_inits[sname] = np.array(qp.scale, dtype=np.float32)
        self.new_inits[zname] = np.array(qp.zero_point, dtype=np.int16 if wide else np.int8)
        qname = tensor + "_quantized"
        dq_out = tensor + "_dequantized"
        domain = {"domain": MS_DOMAIN} if wide else {}
        q = helper.make_node("QuantizeLinear", [source, sname, zname], [qname], name=tensor + "_QuantizeLinear", **domain)
        dq = helper.make_node("DequantizeLinear", [qname, sname, zname], [dq_out], name=tensor + "_DequantizeLinear", **domain)
        return [q, dq], qname, dq_out


def build_qdq_model(model: onnx.ModelProto, quantizable: dict[str, bool], qparams: dict[str, QParams],
                    consts: dict[str, np.ndarray], per_tensor_weights: bool,
                    fixed: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                    wide: set[str] | None = None) -> onnx.ModelProto:
    """Return the QDQ model. `quantizable` maps node names to True for nodes carried in int8;
    `fixed` maps weight names to learned (scale, int8 levels) that replace nearest rounding;
    `wide` names the activations quantized to int16 (their qparams symmetric int16)."""
    b = QDQBuilder(model, consts, per_tensor_weights, fixed, wide)
    graph_outputs = {o.name for o in model.graph.output}
    rename: dict[str, str] = {}     # float tensor -> DQ output consumers read
    out_nodes: list[onnx.NodeProto] = []

    def pair_after(tensor: str) -> list[onnx.NodeProto]:
        if tensor not in qparams or tensor in rename:
            return []
        if tensor in graph_outputs:
            # keep the output's name on the DQ output; the producer writes tensor_float
            nodes, _, _ = b.activation_pair(tensor, qparams[tensor], tensor + "_float")
            nodes[1].output[0] = tensor
            rename[tensor] = tensor
            return nodes
        nodes, _, dq_out = b.activation_pair(tensor, qparams[tensor], tensor)
        rename[tensor] = dq_out
        return nodes

    for vi in graph_inputs(model):
        out_nodes += pair_after(vi.name)
    for node in model.graph.node:
        n = onnx.NodeProto()
        n.CopyFrom(node)
        for i, name in enumerate(n.input):
            if name in rename:
                n.input[i] = rename[name]
        if quantizable.get(node.name, False):
            _quantize_constants(b, n, node, qparams, consts)
        for i, o in enumerate(n.output):
            if o in graph_outputs and o in qparams:
                n.output[i] = o + "_float"
        out_nodes.append(n)
        for o in node.output:
            if o:
                out_nodes += pair_after(o)
    # constant DQ nodes first: they depend on nothing, and keep the node list topological
    nodes = b.nodes + out_nodes
    used = {name for n in nodes for name in n.input}
    inits = [i for i in model.graph.initializer if i.name in used]
    inits += [numpy_helper.from_array(np.asarray(v), k) for k, v in sorted(b.new_inits.items())]
    graph = helper.make_graph(nodes, model.graph.name or "edgevio", list(graph_inputs(model)), list(model.graph.output), inits)
    opset = [helper.make_opsetid(o.domain, max(o.version, 13) if o.domain in ("", "ai.onnx") else o.version) for o in model.opset_import]
    if b.wide and not any(o.domain == MS_DOMAIN for o in opset):
        opset.append(helper.make_opsetid(MS_DOMAIN, 1))
    out = helper.make_model(graph, opset_imports=opset, producer_name="edgevio")
    out.ir_version = model.ir_version
    return out


def weight_axis(node: onnx.NodeProto) -> int:
    """The output-channel axis of a Conv/Gemm/MatMul weight."""
    if node.op_type == "Conv":
        return 0
    if node.op_type == "Gemm":
        return 0 if attr(node, "transB", 0) else 1
    return 1


def has_const_bias(node: onnx.NodeProto, consts) -> bool:
    return node.op_type in ("Conv", "Gemm") and len(node.input) > 2 and bool(node.input[2]) and node.input[2] in consts


def bias_min_scale(node: onnx.NodeProto, s_x: float, consts) -> np.ndarray | None:
    """Per channel, the least weight scale keeping |bias| / (s_x * s_w) well inside int32."""
    if not has_const_bias(node, consts):
        return None
    bias = np.abs(np.asarray(consts[node.input[2]], dtype=np.float64).reshape(-1))
    return bias / (s_x * BIAS_LIMIT)


def _quantize_constants(b: QDQBuilder, n: onnx.NodeProto, orig: onnx.NodeProto, qparams, consts) -> None:
    op = orig.op_type
    if op in ("Conv", "Gemm", "MatMul"):
        x = orig.input[0]
        if x not in qparams:
            return
        w_out, s_w = b.quantize_weight(orig.input[1], weight_axis(orig), bias_min_scale(orig, qparams[x].scale, consts))
        n.input[1] = w_out
        if has_const_bias(orig, consts):
            n.input[2] = b.quantize_bias(orig.input[2], qparams[x].scale, s_w, orig)
    elif op in BINARY or op == "Concat":
        for i, name in enumerate(orig.input):
            if name in consts:
                n.input[i] = b.quantize_const_operand(name)
