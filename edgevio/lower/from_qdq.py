"""Lower a QDQ ONNX model (edgevio's or onnxruntime's) into the integer program.

Pattern: every compute node reads DequantizeLinear outputs (int8 activations, or int8/int32
constants) and its output feeds QuantizeLinear nodes. Each such node becomes one or more
integer steps (edgevio/lower/program.py), with multipliers computed as TFLite does. A
Q -> DQ -> Q chain with no op between becomes a requantize step (or an alias). A compute
node that reads a float tensor nobody quantized would run in float: it is refused with a
sentence naming the node, since the integer back ends have no float path. Q/DQ pairs with
an int16 zero point (com.microsoft, as onnxruntime writes int16 at opset < 21) make int16
tensors, which only the steps of program.WIDE_OPS write, and only concat and reshape read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx

from edgevio.errors import UserError
from edgevio.lower.program import WIDE_OPS, Program, Step, Tensor
from edgevio.onnxutil import attr, attr_str, graph_inputs, initializers, load_model, node_label, static_shapes
from edgevio.refint import tflite_softmax
from edgevio.refint.arith import DEFAULT_ROUNDING, INT32_MAX, ROUNDING_MODES, quantize_multiplier, quantize_multipliers

ADD_LEFT_SHIFT = 20  # TFLite int8 ADD: inputs scaled by 2^20 before rescaling
ACT_RANGE = {"int8": (-128, 127), "int16": (-32768, 32767)}
WIDE_READERS = ("concat", "reshape")  # the steps that may read an int16 tensor


def left_shift_for(bound: int) -> int:
    """Largest shift keeping |v| <= bound below 2^30 after v << shift (see program.py)."""
    return max(0, 30 - int(bound).bit_length())


@dataclass
class QConst:
    """A dequantized constant: integer data, scale(s), zero point(s), per-channel axis."""

    data: np.ndarray
    scale: np.ndarray
    zero_point: np.ndarray
    axis: int | None

    def per_tensor(self) -> bool:
        return self.scale.size == 1

    def dequantized(self) -> np.ndarray:
        if self.per_tensor():
            return (self.data.astype(np.float64) - float(self.zero_point.ravel()[0])) * float(self.scale.ravel()[0])
        shape = [1] * self.data.ndim
        shape[self.axis] = -1
        return (self.data.astype(np.float64) - self.zero_point.reshape(shape)) * self.scale.reshape(shape)


# Elementwise functions of one input that become 256-entry tables (float64, exact once).
def _gelu(x):
    from math import erf

    return 0.5 * x * (1.0 + np.vectorize(erf)(x / math.sqrt(2.0)))


def _gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


UNARY_FUNCS = {
    "Relu": lambda x, n: np.maximum(x, 0.0),
    "Sigmoid": lambda x, n: 1.0 / (1.0 + np.exp(-x)),
    "Tanh": lambda x, n: np.tanh(x),
    "HardSigmoid": lambda x, n: np.clip(attr(n, "alpha", 0.2) * x + attr(n, "beta", 0.5), 0.0, 1.0),
    "HardSwish": lambda x, n: x * np.clip(x / 6.0 + 0.5, 0.0, 1.0),
    "LeakyRelu": lambda x, n: np.where(x >= 0, x, attr(n, "alpha", 0.01) * x),
    "Elu": lambda x, n: np.where(x >= 0, x, attr(n, "alpha", 1.0) * (np.exp(x) - 1.0)),
    "Softplus": lambda x, n: np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0.0),
    "Exp": lambda x, n: np.exp(x),
    "Neg": lambda x, n: -x,
    "Abs": lambda x, n: np.abs(x),
    "Sign": lambda x, n: np.sign(x),
    "Gelu": lambda x, n: _gelu_tanh(x) if attr_str(n, "approximate", "none") == "tanh" else _gelu(x),
}
RESHAPE_OPS = {"Reshape", "Flatten", "Squeeze", "Unsqueeze", "Identity", "Dropout"}


class _Lowering:
    def __init__(self, model: onnx.ModelProto, rounding: str, source: str, partial: bool = False):
        self.model = model
        self.partial = partial  # nodes without a lowering become "cpu" steps (for check)
        self.rounding = rounding
        self.source = source
        self.inits = initializers(model)
        self.shapes = static_shapes(model)
        self.producer: dict[str, onnx.NodeProto] = {}
        self.consumers: dict[str, list[onnx.NodeProto]] = {}
        for node in model.graph.node:
            for o in node.output:
                self.producer[o] = node
            for i in node.input:
                self.consumers.setdefault(i, []).append(node)
        self.tensors: dict[str, Tensor] = {}
        self.steps: list[Step] = []
        self.consts: dict[str, np.ndarray] = {}
        self.alias: dict[str, str] = {}
        self.float_inputs: dict[str, str] = {}
        self.float_outputs: dict[str, str] = {}
        self.inputs: list[str] = []
        self.outputs: list[str] = []
        self.left_float: list[str] = []

    # ---- helpers -------------------------------------------------------------------------
    def invalid(self, node: onnx.NodeProto | None, msg: str) -> UserError:
        """A defect of the model itself (no target lowers it): check refuses it as compile does,
        instead of placing the node on the CPU."""
        exc = self.fail(node, msg)
        exc.model_defect = True
        return exc

    def fail(self, node: onnx.NodeProto | None, msg: str) -> UserError:
        where = f"{self.source}: {node_label(node)}" if node is not None else self.source
        return UserError(f"{where}: {msg}")

    def shape(self, name: str, node: onnx.NodeProto | None = None) -> tuple[int, ...]:
        if name in self.shapes:
            return self.shapes[name]
        raise self.fail(node, f"tensor {name!r} has no static shape (export with static shapes, batch 1).")

    def resolve(self, name: str) -> str:
        while name in self.alias:
            name = self.alias[name]
        return name

    def _qparams(self, node: onnx.NodeProto) -> tuple[np.ndarray, np.ndarray]:
        scale = self.inits.get(node.input[1])
        if scale is None:
            raise self.fail(node, f"scale {node.input[1]!r} is not a constant.")
        if len(node.input) > 2 and node.input[2]:
            zp = self.inits.get(node.input[2])
            if zp is None:
                raise self.fail(node, f"zero point {node.input[2]!r} is not a constant.")
        else:
            zp = np.zeros_like(scale, dtype=np.uint8)
        return np.asarray(scale, dtype=np.float64), np.asarray(zp)

    def act_qparams(self, qnode: onnx.NodeProto) -> tuple[float, int]:
        scale, zp = self._qparams(qnode)
        if scale.size != 1:
            raise self.fail(qnode, "activations must be quantized per tensor (got a per-axis scale).")
        if zp.dtype == np.int16:
            if int(zp.ravel()[0]) != 0:
                raise self.fail(qnode, f"int16 activation zero point is {int(zp.ravel()[0])}; int16 tensors must be symmetric (zero point 0).")
        elif zp.dtype != np.int8:
            raise self.fail(qnode, f"activation zero point has type {zp.dtype}; the Neural-ART takes int8 activations only (quantize with int8 activations).")
        return float(scale.ravel()[0]), int(zp.ravel()[0])

    def act_dtype(self, qnode: onnx.NodeProto) -> str:
        """int16 for a Q/DQ with an int16 zero point (edgevio quantize --output-bits 16), else int8."""
        _, zp = self._qparams(qnode)
        return "int16" if zp.dtype == np.int16 else "int8"

    def act_range(self, y: str) -> dict[str, int]:
        lo, hi = ACT_RANGE[self.tensors[y].dtype]
        return {"act_min": lo, "act_max": hi}

    def check_dtypes(self, node, steps) -> None:
        """int16 tensors are written only by WIDE_OPS and read only by WIDE_READERS (a "cpu"
        step of partial lowering stands for a node no back end runs: its dtypes are the
        model's, reported as they are)."""
        for st in steps:
            if st.op == "cpu":
                continue
            for name in st.outputs:
                if self.tensors[name].dtype == "int16" and st.op not in WIDE_OPS:
                    raise self.fail(node, f"writes the int16 tensor {name!r} with a {st.op} step; int16 tensors come from "
                                          f"{', '.join(WIDE_OPS)} only (quantize with --output-bits 8).")
            for name in st.inputs:
                if self.tensors[name].dtype == "int16" and st.op not in WIDE_READERS:
                    raise self.fail(node, f"reads the int16 tensor {name!r} with a {st.op} step; only concat and reshape "
                                          "read int16 (quantize with --output-bits 8).")

    def add_tensor(self, name: str, shape, scale: float, zp: int, kind: str = "activation", dtype: str = "int8") -> str:
        if name not in self.tensors:
            self.tensors[name] = Tensor(name, tuple(int(d) for d in shape), dtype, float(scale), int(zp), kind)
        return name

    def fresh(self, base: str) -> str:
        name, k = base, 1
        while name in self.tensors or name in self.producer or name in self.inits:
            name = f"{base}_{k}"
            k += 1
        return name

    def input_value(self, name: str, node: onnx.NodeProto):
        """What a compute node's input is: ('act', int8 name) | ('const', QConst) | ('raw', array)."""
        if not name:
            return ("none", None)
        prod = self.producer.get(name)
        if prod is not None and prod.op_type == "DequantizeLinear":
            src = prod.input[0]
            scale, zp = self._qparams(prod)
            self._fold_constant_quantize(src)
            if src in self.inits:
                axis = attr(prod, "axis", 1) if scale.size > 1 else None
                data = self.inits[src]
                if axis is not None and axis < 0:
                    axis += data.ndim
                return ("const", QConst(data, scale.ravel(), zp.ravel().astype(np.int64), axis))
            if scale.size != 1:
                raise self.fail(prod, "activations must be quantized per tensor (got a per-axis scale).")
            return ("act", self.activation_source(src, prod))
        if name in self.inits:
            return ("raw", self.inits[name])
        raise self.fail(node, f"input {name!r} is a float tensor that is not quantized; this op would run in float, which the integer back end cannot do (quantize the model with edgevio quantize).")

    def _fold_constant_quantize(self, name: str) -> None:
        """A QuantizeLinear of a constant (onnxruntime emits these) is an int8 constant."""
        q = self.producer.get(name)
        if name in self.inits or q is None or q.op_type != "QuantizeLinear" or q.input[0] not in self.inits:
            return
        scale, zp = self._qparams(q)
        real = np.asarray(self.inits[q.input[0]], dtype=np.float32)
        if scale.size != 1:
            shape = [1] * real.ndim
            shape[attr(q, "axis", 1)] = -1
            scale, zp = scale.reshape(shape), zp.reshape(shape)
        info = np.iinfo(zp.dtype)
        self.inits[name] = np.clip(np.rint(real / scale.astype(np.float32)) + zp.astype(np.int64), info.min, info.max).astype(zp.dtype)

    def activation_source(self, src: str, dq: onnx.NodeProto) -> str:
        """The int8 tensor a DQ reads: a Q output (created by its producer) or an int8 graph input."""
        src = self.resolve(src)
        if src not in self.tensors:
            scale, zp = self._qparams(dq)
            if zp.dtype != np.int8:
                raise self.fail(dq, f"activation zero point has type {zp.dtype}; only int8 activations are supported.")
            shape = self.shape(src, dq) if src in self.shapes else self.shape(dq.output[0], dq)
            self.add_tensor(src, shape, float(scale.ravel()[0]), int(zp.ravel()[0]))
        elif self.tensors[src].dtype != self.act_dtype(dq):
            raise self.fail(dq, f"reads {src!r} as {self.act_dtype(dq)}, which is {self.tensors[src].dtype}.")
        return src

    def output_q(self, node: onnx.NodeProto, index: int = 0) -> tuple[str, float, int, list[onnx.NodeProto]]:
        """The int8 tensor that quantizes output `index` of `node` (first Q consumer)."""
        out = node.output[index]
        users = self.consumers.get(out, [])
        qs = [u for u in users if u.op_type == "QuantizeLinear"]
        graph_outs = {o.name for o in self.model.graph.output}
        if not qs or len(qs) != len(users) or out in graph_outs:
            raise self.fail(node, f"output {out!r} is not (only) quantized by QuantizeLinear; it would stay float, which the integer back end cannot do.")
        scale, zp = self.act_qparams(qs[0])
        name = self.add_tensor(qs[0].output[0], self.shape(out, node), scale, zp, dtype=self.act_dtype(qs[0]))
        return name, scale, zp, qs[1:]

    def emit(self, op: str, node: onnx.NodeProto, inputs, outputs, params=None, consts=None, suffix: str = "") -> Step:
        base = (node.name or f"{node.op_type}_{node.output[0]}") + suffix
        names = {s.name for s in self.steps}
        name, k = base, 1
        while name in names:
            name, k = f"{base}_{k}", k + 1
        step = Step(op, name, [self.resolve(i) for i in inputs], list(outputs), params or {}, {}, node.name or node.op_type)
        for role, arr in (consts or {}).items():
            key = f"{name}.{role}"
            self.consts[key] = arr
            step.consts[role] = key
        self.steps.append(step)
        return step

    def emit_requantize(self, node, x: str, y: str, suffix: str = "") -> None:
        """y = x in y's scale and zero point."""
        tx, ty = self.tensors[x], self.tensors[y]
        ls = left_shift_for(255)
        m, sh = quantize_multiplier(tx.scale / ty.scale / 2.0 ** ls)
        self.emit("requantize", node, [x], [y], {"x_zp": tx.zero_point, "y_zp": ty.zero_point, "left_shift": ls,
                                                  "mult": m, "shift": sh}, suffix=suffix)

    def finish_output(self, node, y: str, s_y: float, zp_y: int, extra_qs) -> None:
        """Extra Q consumers of the same float tensor with other qparams: requantize steps."""
        for q in extra_qs:
            s2, zp2 = self.act_qparams(q)
            if abs(s2 - s_y) <= 1e-12 * s_y and zp2 == zp_y and self.act_dtype(q) == self.tensors[y].dtype:
                self.alias[q.output[0]] = y
                continue
            out = self.add_tensor(q.output[0], self.tensors[y].shape, s2, zp2, dtype=self.act_dtype(q))
            self.emit_requantize(node, y, out, "_requant")

    def const_tensor(self, qc: QConst, node) -> str:
        """An int8 per-tensor constant operand (add/mul/concat) as a const tensor."""
        if not qc.per_tensor():
            qc = self._to_per_tensor(qc)
        if qc.data.dtype != np.int8:
            raise self.fail(node, f"constant operand has type {qc.data.dtype}; expected int8.")
        name = self.fresh(f"{node.name or node.op_type}_const")
        data = np.ascontiguousarray(qc.data.astype(np.int8))
        self.add_tensor(name, data.shape, float(qc.scale[0]), int(qc.zero_point[0]), kind="const")
        self.consts[name] = data
        return name

    def _to_per_tensor(self, qc: QConst) -> QConst:
        real = qc.dequantized()
        lo, hi = min(real.min(), 0.0), max(real.max(), 0.0)
        scale = (hi - lo) / 255.0 or 1.0
        zp = int(np.clip(round(-128 - lo / scale), -128, 127))
        data = np.clip(np.rint(real / scale) + zp, -128, 127).astype(np.int8)
        return QConst(data, np.array([scale]), np.array([zp]), None)

    def operand(self, name: str, node) -> str:
        kind, v = self.input_value(name, node)
        if kind == "act":
            return v
        if kind == "const":
            return self.const_tensor(v, node)
        raise self.fail(node, f"input {name!r} is a float constant that is not quantized.")

    # ---- graph walk ------------------------------------------------------------------------
    def run(self) -> Program:
        self._inputs()
        for node in self.model.graph.node:
            op = node.op_type
            if op in ("DequantizeLinear", "Constant"):
                continue
            if op == "QuantizeLinear":
                self._quantize_node(node)
                continue
            n_steps = len(self.steps)
            try:
                self._handler(node)(node)
                self.check_dtypes(node, self.steps[n_steps:])
            except UserError as exc:
                if not self.partial or getattr(exc, "model_defect", False):
                    raise
                del self.steps[n_steps:]  # what the handler emitted before it gave up
                reason = str(exc).split(f"{node_label(node)}: ", 1)[-1].split(" (supported:")[0]
                self._opaque(node, reason)
        self._outputs()
        self.check_dtypes(None, self.steps)  # Q -> DQ -> Q chains' requantize steps too
        self._fuse_clamps()
        self._prune()
        self._share_consts()
        return Program(self.tensors, self.steps, self.inputs, self.outputs, self.consts, self.rounding,
                       self.float_inputs, self.float_outputs, {"source": self.source})

    def _handler(self, node):
        op = node.op_type
        handler = getattr(self, f"op_{op}", None)
        if handler is not None:
            return handler
        if op in UNARY_FUNCS:
            return self.op_unary
        if op in RESHAPE_OPS:
            return self.op_reshape
        from edgevio.graph.rewrite import rewrite_hint

        raise self.fail(node, f"op {op} has no integer lowering in edgevio{rewrite_hint(op)} (supported: Conv, Gemm, MatMul with a constant operand, Add, Sub, Mul, Concat, pools, ReduceMean, Softmax, LayerNormalization, elementwise activations, Reshape/Flatten/Squeeze/Unsqueeze/Transpose/Pad/Slice/Split).")

    def _opaque(self, node, reason: str) -> None:
        """A node edgevio cannot lower, as a "cpu" step (partial lowering, for check): it reads
        the int8 or float tensors it reads, writes its quantized (or float) outputs, and
        records why, its MACs and its weight bytes. No back end executes such a step."""
        inputs, weight_bytes = [], 0
        for name in node.input:
            if not name:
                continue
            prod = self.producer.get(name)
            if name in self.inits or (prod is not None and prod.op_type == "DequantizeLinear" and prod.input[0] in self.inits):
                weight_bytes += int(np.asarray(self.inits.get(name if name in self.inits else prod.input[0])).nbytes)
                continue
            if prod is not None and prod.op_type == "DequantizeLinear":
                src = self.resolve(prod.input[0])
                if src not in self.tensors:
                    self.add_tensor(src, self.shapes.get(src, self.shapes.get(name, ())), 1.0, 0)
                inputs.append(src)
                continue
            src = self.resolve(name)
            if src not in self.tensors:  # a float tensor (another cpu step's, or a float input)
                self.add_tensor(src, self.shapes.get(src, ()), 1.0, 0, dtype="float32")
            inputs.append(src)
        outputs = []
        for out in node.output:
            if not out:
                continue
            users = self.consumers.get(out, [])
            qs = [u for u in users if u.op_type == "QuantizeLinear"]
            shape = self.shapes.get(out, ())
            if qs and len(qs) == len(users):
                try:
                    scale, zp = self.act_qparams(qs[0])
                    dtype = self.act_dtype(qs[0])
                except UserError:
                    scale, zp, dtype = 1.0, 0, "int8"
                name = self.add_tensor(qs[0].output[0], shape, scale, zp, dtype=dtype)
                for q in qs[1:]:
                    self.alias[q.output[0]] = name
            else:
                name = self.add_tensor(out, shape, 1.0, 0, dtype="float32")
            outputs.append(name)
        self.emit("cpu", node, inputs, outputs, {"onnx_op": node.op_type, "reason": reason,
                                                 "macs": self._opaque_macs(node), "weight_bytes": weight_bytes})

    def _opaque_macs(self, node) -> int:
        """Multiply-accumulates of the common heavy ops, from static shapes (0 if unknown)."""
        shp = lambda n: self.shapes.get(n) or (np.shape(self.inits[n]) if n in self.inits else None)  # noqa: E731
        a, out = shp(node.input[0]) if node.input else None, shp(node.output[0])
        op = node.op_type
        if op in ("MatMul", "Gemm") and a and out:
            k = a[-2] if op == "Gemm" and attr(node, "transA", 0) else a[-1]
            return int(math.prod(out) * k)
        if op == "Conv" and out and len(node.input) > 1 and shp(node.input[1]):
            w = shp(node.input[1])
            return int(math.prod(out) * math.prod(w[1:]))
        if op in ("LSTM", "GRU") and a and len(node.input) > 2 and shp(node.input[1]) and shp(node.input[2]):
            w, r = shp(node.input[1]), shp(node.input[2])
            return int(a[0] * (math.prod(w) + math.prod(r)))  # seq_len x (W + R) per step
        return 0

    def _inputs(self) -> None:
        for vi in graph_inputs(self.model):
            name = vi.name
            users = self.consumers.get(name, [])
            etype = vi.type.tensor_type.elem_type
            shape = self.shape(name)
            if etype == onnx.TensorProto.INT8:
                dqs = [u for u in users if u.op_type == "DequantizeLinear"]
                if not dqs:
                    raise UserError(f"{self.source}: int8 input {name!r} is not read by a DequantizeLinear node.")
                s, zp = self.act_qparams(dqs[0])
                self.add_tensor(name, shape, s, zp, kind="input")
                self.inputs.append(name)
                continue
            qs = [u for u in users if u.op_type == "QuantizeLinear"]
            if not qs or len(qs) != len(users):
                raise UserError(f"{self.source}: model input {name!r} is not quantized by a QuantizeLinear node: the model is not a QDQ int8 model (run edgevio quantize first).")
            s, zp = self.act_qparams(qs[0])
            if self.act_dtype(qs[0]) != "int8":
                raise UserError(f"{self.source}: model input {name!r} is quantized to int16; model inputs must be int8.")
            q = self.add_tensor(qs[0].output[0], shape, s, zp, kind="input")
            self.inputs.append(q)
            self.float_inputs[name] = q
            for extra in qs[1:]:
                self.alias[extra.output[0]] = q

    def _quantize_node(self, node: onnx.NodeProto) -> None:
        src = node.input[0]
        prod = self.producer.get(src)
        if prod is None:
            return  # a graph input, handled by _inputs
        if prod.op_type != "DequantizeLinear":
            return  # the output of a compute node: created by that node's handler
        kind, x = self.input_value(src, node)
        if kind != "act":
            raise self.fail(node, "quantizes a constant at run time; fold it into an int8 initializer.")
        s_y, zp_y = self.act_qparams(node)
        t = self.tensors[x]
        if abs(t.scale - s_y) <= 1e-12 * s_y and t.zero_point == zp_y and t.dtype == self.act_dtype(node):
            self.alias[node.output[0]] = x
            return
        y = self.add_tensor(node.output[0], t.shape, s_y, zp_y, dtype=self.act_dtype(node))
        self.emit_requantize(node, x, y)

    def _outputs(self) -> None:
        for vo in self.model.graph.output:
            name = vo.name
            prod = self.producer.get(name)
            if prod is not None and prod.op_type == "DequantizeLinear" and prod.input[0] not in self.inits:
                q = self.resolve(prod.input[0])
                self.float_outputs[name] = q
            elif self.resolve(name) in self.tensors:
                q = self.resolve(name)
            else:
                raise UserError(f"{self.source}: model output {name!r} is not produced by a DequantizeLinear of an int8 tensor; the last op would run in float.")
            if q in self.outputs:
                continue
            t = self.tensors[q]
            if t.kind == "input":
                raise UserError(f"{self.source}: model output {name!r} is a model input; nothing to compute.")
            t.kind = "output"
            self.outputs.append(q)

    # ---- ops with weights ------------------------------------------------------------------
    def _weights_bias(self, node, w: QConst, b_name: str, s_x: float, s_y: float, out_axis: int):
        """Per-output-channel (M, shift), int32 bias in the accumulator scale s_x * s_w[c]."""
        if w.data.dtype != np.int8:
            raise self.fail(node, f"weights have type {w.data.dtype}; expected int8 (symmetric, zero point 0).")
        if np.any(w.zero_point != 0):
            raise self.fail(node, "weights must be symmetric (zero point 0), as the Neural-ART requires.")
        n_out = w.data.shape[out_axis]
        s_w = np.broadcast_to(w.scale.astype(np.float64), (n_out,)) if w.per_tensor() else w.scale.astype(np.float64)
        if not w.per_tensor() and w.axis != out_axis:
            raise self.fail(node, f"weights are quantized per channel along axis {w.axis}; expected the output-channel axis {out_axis}.")
        acc_scale = s_x * s_w
        bias = np.zeros(n_out, dtype=np.int32)
        if b_name:
            kind, b = self.input_value(b_name, node)
            if kind == "const":
                if b.data.dtype == np.int32 and np.allclose(np.broadcast_to(b.scale, (n_out,)), acc_scale, rtol=1e-5, atol=0):
                    bias = b.data.astype(np.int32).reshape(n_out)
                else:  # a bias in another scale: re-express it in the accumulator's
                    bias = self._bias_from_float(node, b.dequantized().reshape(n_out), acc_scale)
            elif kind == "raw":
                bias = self._bias_from_float(node, np.asarray(b, dtype=np.float64).reshape(n_out), acc_scale)
        mult, shift = quantize_multipliers(acc_scale / s_y)
        return bias, mult, shift

    def _bias_from_float(self, node, real: np.ndarray, acc_scale: np.ndarray) -> np.ndarray:
        q = np.rint(real / acc_scale)
        if np.any(np.abs(q) > INT32_MAX):
            raise self.invalid(node, "bias does not fit int32 in the accumulator scale.")
        return q.astype(np.int32)

    def _check_acc(self, node, w_rows: np.ndarray, bias: np.ndarray) -> None:
        """|acc| <= sum|w| * 255 + |bias| must fit int32 (the C kernels accumulate in int32)."""
        bound = np.abs(w_rows.astype(np.int64)).reshape(w_rows.shape[0], -1).sum(axis=1) * 255 + np.abs(bias.astype(np.int64))
        worst = int(bound.max()) if bound.size else 0
        if worst > INT32_MAX:
            raise self.fail(node, f"the int32 accumulator could overflow (bound {worst} > 2^31-1); split the layer.")

    def op_Conv(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        wk, w = self.input_value(node.input[1], node)
        if kind != "act" or wk != "const":
            raise self.fail(node, "needs a quantized activation input and constant quantized weights.")
        xt = self.tensors[x]
        y, s_y, zp_y, extra = self.output_q(node)
        wdata = w.data
        spatial = wdata.ndim - 2
        if spatial not in (1, 2):
            raise self.fail(node, f"{spatial}-D convolution is not supported (1-D and 2-D only).")
        bias, mult, shift = self._weights_bias(node, w, node.input[2] if len(node.input) > 2 else "", xt.scale, s_y, 0)
        self._check_acc(node, wdata, bias)
        w4 = wdata.reshape(wdata.shape[:2] + (1,) + wdata.shape[2:]) if spatial == 1 else wdata
        x4 = (1, xt.shape[1], 1, xt.shape[2]) if spatial == 1 else tuple(xt.shape)
        yshape = self.tensors[y].shape
        y4 = (1, yshape[1], 1, yshape[2]) if spatial == 1 else tuple(yshape)
        kh, kw = w4.shape[2:]
        strides, pads, dil = self._window_attrs(node, spatial, x4, (kh, kw), y4)
        self.emit("conv", node, [x], [y], {
            "strides": strides, "pads": pads, "dilations": dil, "groups": int(attr(node, "group", 1)),
            "x_zp": xt.zero_point, "y_zp": zp_y, **self.act_range(y),
            "x_shape4": list(x4), "y_shape4": list(y4)},
            {"weight": np.ascontiguousarray(w4.astype(np.int8)), "bias": bias, "multiplier": mult, "shift": shift})
        self.finish_output(node, y, s_y, zp_y, extra)

    def _window_attrs(self, node, spatial, x4, kernel, y4):
        """strides, pads [t, l, b, r], dilations in the 2-D view, checked against y's shape."""
        strides = list(attr(node, "strides", [1] * spatial))
        dil = list(attr(node, "dilations", [1] * spatial))
        pads = list(attr(node, "pads", [0] * (2 * spatial)))
        auto = attr_str(node, "auto_pad", "NOTSET")
        if spatial == 1:
            strides, dil, pads = [1] + strides, [1] + dil, [0, pads[0], 0, pads[1]]
        else:
            pads = [pads[0], pads[1], pads[2], pads[3]]
        if auto in ("SAME_UPPER", "SAME_LOWER"):
            pads = [0, 0, 0, 0]
            for i, (n_in, n_out) in enumerate(zip(x4[2:], y4[2:])):
                span = dil[i] * (kernel[i] - 1) + 1
                total = max((n_out - 1) * strides[i] + span - n_in, 0)
                small, big = total // 2, total - total // 2
                first, last = (small, big) if auto == "SAME_UPPER" else (big, small)
                pads[i], pads[i + 2] = first, last
        elif auto not in ("NOTSET", "VALID"):
            raise self.fail(node, f"auto_pad {auto} is not supported.")
        if attr(node, "ceil_mode", 0):
            raise self.fail(node, "ceil_mode=1 is not supported; export with ceil_mode=0.")
        for i in range(2):
            span = dil[i] * (kernel[i] - 1) + 1
            n_out = (x4[2 + i] + pads[i] + pads[i + 2] - span) // strides[i] + 1
            if n_out != y4[2 + i]:
                raise self.fail(node, f"output size {y4[2 + i]} along spatial axis {i} does not match the window arithmetic ({n_out}).")
        return [int(v) for v in strides], [int(v) for v in pads], [int(v) for v in dil]

    def op_Gemm(self, node) -> None:
        if attr(node, "transA", 0):
            raise self.fail(node, "transA=1 is not supported.")
        alpha, beta = float(attr(node, "alpha", 1.0)), float(attr(node, "beta", 1.0))
        kind, x = self.input_value(node.input[0], node)
        wk, w = self.input_value(node.input[1], node)
        if kind != "act" or wk != "const":
            raise self.fail(node, "needs a quantized activation and a constant quantized weight (a Gemm of two runtime tensors runs on the CPU of the STM32N6; replace it, e.g. by convolutional self-attention as seed000_csa does).")
        if alpha != 1.0 or (beta != 1.0 and len(node.input) > 2 and node.input[2]):
            raise self.fail(node, f"alpha={alpha}, beta={beta} are not supported (fold them into the weights).")
        if attr(node, "transB", 0):
            self._fc(node, x, w, node.input[2] if len(node.input) > 2 else "", out_axis=0)
        else:
            wt = QConst(np.ascontiguousarray(w.data.T), w.scale, w.zero_point, None if w.axis is None else 1 - w.axis)
            self._fc(node, x, wt, node.input[2] if len(node.input) > 2 else "", out_axis=0)

    def op_MatMul(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        wk, w = self.input_value(node.input[1], node)
        if kind != "act" or wk != "const" or w.data.ndim != 2:
            raise self.fail(node, "MatMul between two runtime tensors (attention's QK^T or PV) has no integer lowering; it runs on the CPU of the STM32N6 (run `edgevio rewrite` on the float model first: rule matmul-to-mul-conv makes it a Mul and a 1x1 Conv).")
        wt = QConst(np.ascontiguousarray(w.data.T), w.scale, w.zero_point, None if w.axis is None else 1 - w.axis)
        self._fc(node, x, wt, "", out_axis=0)

    def _fc(self, node, x: str, w: QConst, b_name: str, out_axis: int) -> None:
        xt = self.tensors[x]
        y, s_y, zp_y, extra = self.output_q(node)
        if xt.shape[-1] != w.data.shape[1]:
            raise self.fail(node, f"input width {xt.shape[-1]} does not match the weight's {w.data.shape[1]}.")
        bias, mult, shift = self._weights_bias(node, w, b_name, xt.scale, s_y, out_axis)
        self._check_acc(node, w.data, bias)
        self.emit("fc", node, [x], [y], {"x_zp": xt.zero_point, "y_zp": zp_y, **self.act_range(y)},
                  {"weight": np.ascontiguousarray(w.data.astype(np.int8)), "bias": bias, "multiplier": mult, "shift": shift})
        self.finish_output(node, y, s_y, zp_y, extra)

    # ---- elementwise ------------------------------------------------------------------------
    def _binary(self, node, op: str) -> None:
        a = self.operand(node.input[0], node)
        b = self.operand(node.input[1], node)
        y, s_y, zp_y, extra = self.output_q(node)
        ta, tb = self.tensors[a], self.tensors[b]
        try:
            np.broadcast_shapes(ta.shape, tb.shape)
        except ValueError:
            raise self.fail(node, f"operand shapes {ta.shape} and {tb.shape} do not broadcast.") from None
        if op == "mul":
            ls = left_shift_for(255 * 255)
            m, sh = quantize_multiplier(ta.scale * tb.scale / s_y / 2.0 ** ls)
            params = {"a_zp": ta.zero_point, "b_zp": tb.zero_point, "y_zp": zp_y, "left_shift": ls, "y_mult": m, "y_shift": sh}
        else:
            # int8 y: TFLite's 20 bits. int16 y: its LSB can be ~2^18 times finer than the
            # inputs', so each rescaled operand's rounding (2^-left_shift of an input LSB) would
            # cost up to 0.25 LSB of y at 20; 22 (255 << 22 < 2^30, the sum of two halves too)
            # leaves a quarter of that
            ls = left_shift_for(255) if self.tensors[y].dtype == "int16" else ADD_LEFT_SHIFT
            twice_max = 2.0 * max(ta.scale, tb.scale)
            am, ash = quantize_multiplier(ta.scale / twice_max)
            bm, bsh = quantize_multiplier(tb.scale / twice_max)
            ym, ysh = quantize_multiplier(twice_max / ((1 << ls) * s_y))
            params = {"a_zp": ta.zero_point, "b_zp": tb.zero_point, "y_zp": zp_y, "left_shift": ls,
                      "a_mult": am, "a_shift": ash, "b_mult": bm, "b_shift": bsh, "y_mult": ym, "y_shift": ysh}
        params.update({**self.act_range(y), "a_shape": list(ta.shape), "b_shape": list(tb.shape)})
        self.emit(op, node, [a, b], [y], params)
        self.finish_output(node, y, s_y, zp_y, extra)

    def op_Add(self, node):
        self._binary(node, "add")

    def op_Sub(self, node):
        self._binary(node, "sub")

    def op_Mul(self, node):
        self._binary(node, "mul")

    def op_unary(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        y, s_y, zp_y, extra = self.output_q(node)
        q = np.arange(-128, 128, dtype=np.float64)
        real = (q - xt.zero_point) * xt.scale
        with np.errstate(over="ignore", invalid="ignore"):
            fy = UNARY_FUNCS[node.op_type](real, node)
        self._emit_table(node, x, y, fy, s_y, zp_y)
        self.finish_output(node, y, s_y, zp_y, extra)

    def _emit_table(self, node, x: str, y: str, fy: np.ndarray, s_y: float, zp_y: int) -> None:
        fy = np.nan_to_num(np.asarray(fy, dtype=np.float64), nan=0.0, posinf=1e30, neginf=-1e30)
        table = np.clip(np.rint(np.clip(fy / s_y, -1e9, 1e9)) + zp_y, -128, 127).astype(np.int8)
        self.emit("lut", node, [x], [y], {"function": node.op_type}, {"table": table})

    def op_Clip(self, node) -> None:
        lo, hi = -np.inf, np.inf
        if len(node.input) > 1 and node.input[1]:
            lo = float(self._scalar(node.input[1], node))
        if len(node.input) > 2 and node.input[2]:
            hi = float(self._scalar(node.input[2], node))
        if attr(node, "min") is not None:
            lo = float(attr(node, "min"))
        if attr(node, "max") is not None:
            hi = float(attr(node, "max"))
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        y, s_y, zp_y, extra = self.output_q(node)
        real = (np.arange(-128, 128, dtype=np.float64) - xt.zero_point) * xt.scale
        self._emit_table(node, x, y, np.clip(real, lo, hi), s_y, zp_y)
        self.finish_output(node, y, s_y, zp_y, extra)

    def _scalar(self, name: str, node) -> float:
        kind, v = self.input_value(name, node)
        if kind == "raw":
            return float(np.asarray(v).ravel()[0])
        if kind == "const":
            return float(v.dequantized().ravel()[0])
        raise self.fail(node, f"input {name!r} must be a constant.")

    def op_Softmax(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        axis = int(attr(node, "axis", -1))
        rank = len(xt.shape)
        if axis % rank != rank - 1:
            raise self.fail(node, f"softmax over axis {axis} is not supported; only the last axis (transpose first).")
        if xt.shape[-1] > tflite_softmax.MAX_ROW:
            raise self.fail(node, f"softmax rows of {xt.shape[-1]} elements are not supported: the sum of a row's "
                                  f"exps (Q12.19, as TFLite) overflows int32 beyond {tflite_softmax.MAX_ROW}.")
        y, s_y, zp_y, extra = self.output_q(node)
        params, exp_table = tflite_softmax.step_constants(xt.scale, s_y, self.rounding)
        self.emit("softmax", node, [x], [y], {"axis": rank - 1, "x_zp": xt.zero_point, "y_zp": zp_y, **params},
                  {"exp_table": exp_table})
        self.finish_output(node, y, s_y, zp_y, extra)

    def op_LayerNormalization(self, node) -> None:
        """Normalization over the last axis in integers (the layernorm step, program.py): the
        input's scale cancels out of (x - mean) / std, so only epsilon needs it."""
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        rank, c = len(xt.shape), int(xt.shape[-1])
        if int(attr(node, "axis", -1)) % rank != rank - 1:
            raise self.fail(node, "normalizes more than the last axis; only the last axis is supported.")
        if any(o for o in node.output[1:]):
            raise self.fail(node, "its Mean or InvStdDev output is read; only Y is supported.")
        if c > 1 << 16:
            raise self.fail(node, f"normalizes {c} elements; at most 65536 are supported.")
        params = []
        for name, default in ((node.input[1], 1.0), (node.input[2] if len(node.input) > 2 else "", 0.0)):
            k, v = self.input_value(name, node)
            if k == "none":
                v = np.full(c, default)
            elif k == "const":
                v = v.dequantized()
            elif k != "raw":
                raise self.fail(node, "its scale and bias must be constants.")
            params.append(np.broadcast_to(np.asarray(v, dtype=np.float64).ravel(), (c,)))
        gamma, beta = params
        y, s_y, zp_y, extra = self.output_q(node)
        frac = 15 - ((c - 1).bit_length() + 1) // 2  # |n| <= sqrt(C - 1) 2^F < 2^15
        s_g = max(float(np.max(np.abs(gamma))) / ((1 << 14) - 1), float(np.max(np.abs(beta))) * 2.0 ** frac / 2.0 ** 29)
        s_g = s_g or 1.0
        g_q = np.clip(np.rint(gamma / s_g), -(1 << 14) + 1, (1 << 14) - 1).astype(np.int32)
        b_q = np.clip(np.rint(beta * 2.0 ** frac / s_g), -(1 << 29), 1 << 29).astype(np.int32)
        m, sh = quantize_multiplier(s_g * 2.0 ** -frac / s_y)
        eps = min(float(attr(node, "epsilon", 1e-5)) * c * c / xt.scale ** 2, 2.0 ** 40)
        self.emit("layernorm", node, [x], [y], {"x_zp": xt.zero_point, "y_zp": zp_y, "eps": int(round(eps)),
                                                "frac_bits": frac, "y_mult": m, "y_shift": sh},
                  {"gamma": g_q, "beta": b_q})
        self.finish_output(node, y, s_y, zp_y, extra)

    def op_Concat(self, node) -> None:
        xs = [self.operand(n, node) for n in node.input]
        y, s_y, zp_y, extra = self.output_q(node)
        rank = len(self.tensors[y].shape)
        axis = int(attr(node, "axis")) % rank
        per_input = []
        # |x - zp| <= 65535 for an int16 input (zero point 0: 32768), 255 for int8
        ls = left_shift_for(65535 if any(self.tensors[x].dtype == "int16" for x in xs) else 255)
        for x in xs:
            t = self.tensors[x]
            ident = abs(t.scale - s_y) <= 1e-12 * s_y and t.zero_point == zp_y and t.dtype == self.tensors[y].dtype
            m, sh = (0, 0) if ident else quantize_multiplier(t.scale / s_y / 2.0 ** ls)
            per_input.append({"zp": t.zero_point, "mult": m, "shift": sh, "identity": bool(ident)})
        self.emit("concat", node, xs, [y], {"axis": axis, "y_zp": zp_y, "left_shift": ls, "inputs": per_input})
        self.finish_output(node, y, s_y, zp_y, extra)

    # ---- pools and reductions ---------------------------------------------------------------
    def _pool_view(self, node, xt: Tensor):
        if len(xt.shape) == 3:
            return 1, (1, xt.shape[1], 1, xt.shape[2])
        if len(xt.shape) == 4:
            return 2, tuple(xt.shape)
        raise self.fail(node, f"pooling needs a 3-D or 4-D input, got shape {xt.shape}.")

    def _emit_pool(self, node, kind_op: str, x: str, x4, y4, kernel, strides, pads, dil, count_include_pad=0):
        xt = self.tensors[x]
        y, s_y, zp_y, extra = self.output_q(node)
        params = {"kernel": [int(k) for k in kernel], "strides": strides, "pads": pads, "dilations": dil,
                  "x_shape4": list(x4), "y_shape4": list(y4)}
        if kind_op == "maxpool":
            same = abs(xt.scale - s_y) <= 1e-12 * s_y and xt.zero_point == zp_y
            target = y if same else self.add_tensor(self.fresh(f"{y}_maxpool"), self.tensors[y].shape, xt.scale, xt.zero_point)
            self.emit("maxpool", node, [x], [target], params)
            if not same:
                self.emit_requantize(node, target, y, "_requant")
        else:
            taps = int(kernel[0]) * int(kernel[1])
            counts = np.arange(taps + 1, dtype=np.float64)
            counts[0] = np.inf  # never used: every window has at least one real tap
            ls = left_shift_for(255 * taps)
            mult, shift = quantize_multipliers(xt.scale / (s_y * counts) / 2.0 ** ls)
            params.update({"count_include_pad": int(count_include_pad), "x_zp": xt.zero_point, "y_zp": zp_y, "left_shift": ls})
            self.emit("avgpool", node, [x], [y], params, {"multiplier": mult, "shift": shift})
        self.finish_output(node, y, s_y, zp_y, extra)

    def _pool(self, node, kind_op: str) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        spatial, x4 = self._pool_view(node, xt)
        out_shape = self.shape(node.output[0], node)
        y4 = (1, out_shape[1], 1, out_shape[2]) if spatial == 1 else tuple(out_shape)
        kernel = list(attr(node, "kernel_shape"))
        kernel = [1] + kernel if spatial == 1 else kernel
        strides, pads, dil = self._window_attrs(node, spatial, x4, kernel, y4)
        self._emit_pool(node, kind_op, x, x4, y4, kernel, strides, pads, dil, attr(node, "count_include_pad", 0))

    def op_MaxPool(self, node):
        if len(node.output) > 1 and node.output[1]:
            raise self.fail(node, "MaxPool indices output is not supported.")
        self._pool(node, "maxpool")

    def op_AveragePool(self, node):
        self._pool(node, "avgpool")

    def _global(self, node, kind_op: str, axes: list[int]) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        rank = len(xt.shape)
        axes = sorted(a % rank for a in axes)
        if not axes or axes[0] == 0 or axes != list(range(axes[0], axes[-1] + 1)):
            raise self.fail(node, f"reduction over axes {axes} is not supported (contiguous non-batch axes only).")
        before = int(np.prod(xt.shape[1:axes[0]], dtype=np.int64))
        red = int(np.prod([xt.shape[a] for a in axes], dtype=np.int64))
        after = int(np.prod(xt.shape[axes[-1] + 1:], dtype=np.int64))
        if after == 1:  # trailing reduction: pool along W
            x4, kernel, y4 = (1, before, 1, red), (1, red), (1, before, 1, 1)
        else:
            x4, kernel, y4 = (1, before, red, after), (red, 1), (1, before, 1, after)
        self._emit_pool(node, kind_op, x, x4, y4, kernel, [1, 1], [0, 0, 0, 0], [1, 1])

    def op_GlobalAveragePool(self, node):
        rank = len(self.shape(node.input[0], node))
        self._global(node, "avgpool", list(range(2, rank)))

    def op_GlobalMaxPool(self, node):
        rank = len(self.shape(node.input[0], node))
        self._global(node, "maxpool", list(range(2, rank)))

    def _reduce_axes(self, node) -> list[int]:
        axes = attr(node, "axes")
        if axes is None and len(node.input) > 1 and node.input[1]:
            axes = [int(a) for a in np.asarray(self.inits[node.input[1]]).ravel()] if node.input[1] in self.inits else None
            if axes is None:
                raise self.fail(node, "axes must be a constant.")
        if axes is None:
            axes = list(range(len(self.shape(node.input[0], node))))
        return list(axes)

    def op_ReduceMean(self, node):
        self._global(node, "avgpool", self._reduce_axes(node))

    def op_ReduceMax(self, node):
        self._global(node, "maxpool", self._reduce_axes(node))

    # ---- data movement ----------------------------------------------------------------------
    def _move(self, node, op: str, x: str, params: dict) -> None:
        xt = self.tensors[x]
        y, s_y, zp_y, extra = self.output_q(node)
        same = abs(xt.scale - s_y) <= 1e-12 * s_y and xt.zero_point == zp_y and xt.dtype == self.tensors[y].dtype
        target = y if same else self.add_tensor(self.fresh(f"{y}_{op}"), self.tensors[y].shape, xt.scale, xt.zero_point,
                                                dtype=xt.dtype)
        self.emit(op, node, [x], [target], params)
        if not same:
            self.emit_requantize(node, target, y, "_requant")
        self.finish_output(node, y, s_y, zp_y, extra)

    def op_reshape(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        if int(np.prod(self.tensors[x].shape)) != int(np.prod(self.shape(node.output[0], node))):
            raise self.fail(node, "reshape changes the number of elements.")
        self._move(node, "reshape", x, {})

    def op_Transpose(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        rank = len(self.tensors[x].shape)
        perm = [int(p) for p in attr(node, "perm", list(reversed(range(rank))))]
        self._move(node, "transpose", x, {"perm": perm})

    def op_Pad(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        if attr_str(node, "mode", "constant") != "constant":
            raise self.fail(node, "only constant padding is supported.")
        if len(node.input) > 3 and node.input[3]:
            raise self.fail(node, "the axes input of Pad is not supported.")
        pads_arr = attr(node, "pads")
        if pads_arr is None:
            pk, pv = self.input_value(node.input[1], node)
            if pk != "raw":
                raise self.fail(node, "pads must be a constant.")
            pads_arr = np.asarray(pv).ravel().tolist()
        if any(int(p) < 0 for p in pads_arr):
            raise self.fail(node, "negative pads are not supported.")
        value = 0.0
        if len(node.input) > 2 and node.input[2]:
            value = self._scalar(node.input[2], node)
        xt = self.tensors[x]
        qv = int(np.clip(np.rint(value / xt.scale) + xt.zero_point, -128, 127))
        self._move(node, "pad", x, {"pads": [int(p) for p in pads_arr], "value": qv})

    def _slice_params(self, shape, starts, ends, axes, steps, node) -> dict:
        rank = len(shape)
        s_all, e_all, st_all = [0] * rank, list(shape), [1] * rank
        for s, e, a, st in zip(starts, ends, axes, steps):
            a = int(a) % rank
            if st < 1:
                raise self.fail(node, "slices with negative or zero steps are not supported.")
            dim = shape[a]
            s = int(s) + dim if s < 0 else int(s)
            e = int(e) + dim if e < 0 else int(e)
            s_all[a], e_all[a], st_all[a] = max(0, min(s, dim)), max(0, min(e, dim)), int(st)
        return {"starts": s_all, "ends": e_all, "steps": st_all}

    def op_Slice(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        shape = self.tensors[x].shape

        def const(i, default):
            if len(node.input) > i and node.input[i]:
                k, v = self.input_value(node.input[i], node)
                if k != "raw":
                    raise self.fail(node, f"input {node.input[i]!r} must be a constant.")
                return [int(a) for a in np.asarray(v).ravel()]
            return default

        starts, ends = const(1, None), const(2, None)
        axes = const(3, list(range(len(starts))))
        steps = const(4, [1] * len(starts))
        self._move(node, "slice", x, self._slice_params(shape, starts, ends, axes, steps, node))

    def op_Split(self, node) -> None:
        kind, x = self.input_value(node.input[0], node)
        if kind != "act":
            raise self.fail(node, "needs a quantized activation input.")
        xt = self.tensors[x]
        rank = len(xt.shape)
        axis = int(attr(node, "axis", 0)) % rank
        sizes = [self.shape(o, node)[axis] for o in node.output]
        start = 0
        for i, size in enumerate(sizes):
            y, s_y, zp_y, extra = self.output_q(node, i)
            p = self._slice_params(xt.shape, [start], [start + size], [axis], [1], node)
            same = abs(xt.scale - s_y) <= 1e-12 * s_y and xt.zero_point == zp_y
            target = y if same else self.add_tensor(self.fresh(f"{y}_slice"), self.tensors[y].shape, xt.scale, xt.zero_point)
            self.emit("slice", node, [x], [target], p, suffix=f"_{i}")
            if not same:
                self.emit_requantize(node, target, y, f"_{i}_requant")
            self.finish_output(node, y, s_y, zp_y, extra)
            start += size

    # ---- clean-up passes --------------------------------------------------------------------
    def _fuse_clamps(self) -> None:
        """Fold a Relu/Clip table that is a pure clamp into the producing step's act range."""
        uses: dict[str, int] = {}
        for s in self.steps:
            for i in s.inputs:
                uses[i] = uses.get(i, 0) + 1
        producer = {s.outputs[0]: s for s in self.steps}
        keep = []
        for s in self.steps:
            if s.op == "lut":
                x, y = s.inputs[0], s.outputs[0]
                tx, ty = self.tensors[x], self.tensors[y]
                prod = producer.get(x)
                table = self.consts[s.consts["table"]].astype(np.int16)
                ident = np.arange(-128, 128, dtype=np.int16)
                lo, hi = int(table.min()), int(table.max())
                is_clamp = np.array_equal(table, np.clip(ident, lo, hi))
                if (is_clamp and prod is not None and prod.op in ("conv", "fc", "add", "sub", "mul")
                        and uses.get(x, 0) == 1 and tx.kind == "activation"
                        and abs(tx.scale - ty.scale) <= 1e-12 * ty.scale and tx.zero_point == ty.zero_point):
                    prod.params["act_min"] = max(prod.params["act_min"], lo)
                    prod.params["act_max"] = min(prod.params["act_max"], hi)
                    prod.outputs = [y]
                    prod.source = f"{prod.source}+{s.source}"
                    producer[y] = prod
                    del self.consts[s.consts["table"]]
                    del self.tensors[x]
                    continue
            keep.append(s)
        self.steps = keep

    def _share_consts(self) -> None:
        """Steps whose constants are equal arrays (an unrolled recurrence's weights, equal
        lookup tables) refer to one copy: weights are counted, and emitted, once."""
        first: dict[tuple, str] = {}
        for st in self.steps:
            for role, key in st.consts.items():
                if key in self.tensors:  # a const operand tensor is referenced by name
                    continue
                arr = self.consts[key]
                sig = (arr.dtype.str, arr.shape, arr.tobytes())
                keep = first.setdefault(sig, key)
                if keep != key:
                    st.consts[role] = keep
                    del self.consts[key]

    def _prune(self) -> None:
        """Drop steps nobody reads and tensors nobody references."""
        needed = set(self.outputs)
        kept: list[Step] = []
        for s in reversed(self.steps):
            if any(o in needed for o in s.outputs):
                kept.append(s)
                needed.update(s.inputs)
        self.steps = list(reversed(kept))
        used = set(self.inputs) | set(self.outputs)
        for s in self.steps:
            used.update(s.inputs)
            used.update(s.outputs)
        self.tensors = {k: v for k, v in self.tensors.items() if k in used}
        step_consts = {key for s in self.steps for key in s.consts.values()}
        self.consts = {k: v for k, v in self.consts.items() if k in step_consts or (k in self.tensors and self.tensors[k].kind == "const")}


def lower_qdq(model: str | Path | onnx.ModelProto, rounding: str = DEFAULT_ROUNDING, partial: bool = False) -> Program:
    """QDQ ONNX model -> integer program. Raises UserError naming the node it cannot lower,
    or with partial=True (edgevio check) makes each such node an opaque "cpu" step."""
    if rounding not in ROUNDING_MODES:
        raise UserError(f"rounding mode {rounding!r} is not one of {', '.join(ROUNDING_MODES)}.")
    source = Path(model).name if not isinstance(model, onnx.ModelProto) else (model.graph.name or "model")
    proto = load_model(model, "quantized model")
    if not any(n.op_type == "QuantizeLinear" for n in proto.graph.node):
        raise UserError(f"{source} has no QuantizeLinear nodes: it is a float model; quantize it first (edgevio quantize).")
    return _Lowering(proto, rounding, source, partial).run()
