"""Small ONNX helpers shared by the quantizer and the lowering: loading with clear errors,
attribute access, initializer and shape maps."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper

from edgevio.errors import UserError


def load_model(path: str | Path | onnx.ModelProto, what: str = "model") -> onnx.ModelProto:
    """Load and structurally check an ONNX file; any failure is one UserError sentence."""
    if isinstance(path, onnx.ModelProto):
        return path
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} file {path} does not exist.")
    data = path.read_bytes()
    if not data:
        raise UserError(f"{what} file {path} is empty.")
    try:
        model = onnx.load_model_from_string(data)
    except Exception:
        raise UserError(f"{what} file {path} is not an ONNX model (it does not parse as an ONNX protobuf; truncated or another format?).") from None
    if not model.graph.node and not model.graph.output:
        raise UserError(f"{what} file {path} is not an ONNX model (no graph found; truncated or another format?).")
    validate_model(model, f"{what} file {path}")
    return model


# the largest tensor a model may declare (elements): shapes past it are refused from the
# metadata, before anything is allocated (the int8 targets hold a few MB)
MAX_TENSOR_ELEMENTS = 1 << 28
QDQ_OPS = ("QuantizeLinear", "DequantizeLinear")


def validate_model(model: onnx.ModelProto, where: str) -> None:
    """Refuse, in one sentence naming the node or tensor, a model the tools downstream could
    misread or crash on: IR version or opset newer than this onnx, ONNX checker failures
    (cycles, duplicate or undefined names, unregistered ops, initializers shorter than their
    declared shape), declared shapes too large to allocate, and Q/DQ scales that are not
    finite and > 0."""
    if model.ir_version > onnx.IR_VERSION:
        raise UserError(f"{where} has ONNX IR version {model.ir_version}; this onnx {onnx.__version__} reads up to "
                        f"{onnx.IR_VERSION}.")
    newest = onnx.defs.onnx_opset_version()
    for op in model.opset_import:
        if op.domain in ("", "ai.onnx") and op.version > newest:
            raise UserError(f"{where} uses opset {op.version}; this onnx {onnx.__version__} knows opsets up to {newest}.")
    _check_names(model.graph, where)
    if not model.graph.output:  # nothing to compute: compile would write a model.h that does not compile
        raise UserError(f"{where} has a graph with no outputs; export the model with its outputs declared.")
    inits = {t.name for t in model.graph.initializer}
    for vi in model.graph.input:
        if vi.name in inits:
            continue
        kind = vi.type.WhichOneof("value")
        et = vi.type.tensor_type.elem_type if kind == "tensor_type" else None
        if et not in NUMERIC_INPUT_TYPES:
            what = (onnx.TensorProto.DataType.Name(et) if et is not None and et in onnx.TensorProto.DataType.values()
                    else (kind or "no type"))
            raise UserError(f"graph input {vi.name!r} of {where} is of type {what}; the inputs must be float "
                            "(or integer) tensors.")
    for t in list(model.graph.initializer):
        _check_size(t.name, [int(d) for d in t.dims], where, "initializer")
    for vi in list(model.graph.input) + list(model.graph.output) + list(model.graph.value_info):
        dims = [d.dim_value for d in vi.type.tensor_type.shape.dim if d.HasField("dim_value")]
        _check_size(vi.name, dims, where, "tensor")
    try:
        onnx.checker.check_model(model)
    except Exception as exc:
        # the checker's message spans lines (it prints the node): one line, bounded
        text = " ".join(str(exc).split()) or exc.__class__.__name__
        raise UserError(f"{where} is not a valid ONNX model: {text[:300]}{'...' if len(text) > 300 else ''}") from None
    consts = {t.name: t for t in model.graph.initializer}
    for node in model.graph.node:  # scales given by Constant nodes count too
        if node.op_type == "Constant" and node.output and attr(node, "value") is not None:
            consts.setdefault(node.output[0], attr(node, "value"))
    for node in model.graph.node:
        if node.op_type in QDQ_OPS and len(node.input) > 1 and node.input[1] in consts:
            scale = numpy_helper.to_array(consts[node.input[1]]).astype(np.float64)
            if scale.size == 0 or not np.all(np.isfinite(scale)) or not np.all(scale > 0):
                bad = scale[~(np.isfinite(scale) & (scale > 0))] if scale.size else scale
                raise UserError(f"{node_label(node)} of {where} has scale {bad.ravel()[:1].tolist() or '[]'} "
                                f"({node.input[1]!r}); a quantization scale must be finite and > 0.")


# element types a graph input may have: the tools feed float (or integer) arrays
NUMERIC_INPUT_TYPES = {getattr(onnx.TensorProto, t) for t in (
    "FLOAT", "DOUBLE", "FLOAT16", "BFLOAT16", "INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "INT64", "UINT64")}
MAX_NAME_CHARS = 4096
_CONTROL = re.compile("[\x00-\x1f\x7f]")  # the control characters a name may not hold


def _check_names(graph: onnx.GraphProto, where: str) -> None:
    """Node and tensor names are printed, written into C comments and zip members: refuse
    control characters and names past MAX_NAME_CHARS, in one sentence."""
    def names():
        for n in graph.node:
            yield "node", n.name
            for t in list(n.input) + list(n.output):
                yield "tensor", t
        for t in graph.initializer:
            yield "initializer", t.name
        for vi in list(graph.input) + list(graph.output) + list(graph.value_info):
            yield "tensor", vi.name
    for kind, name in names():
        if not isinstance(name, str):  # protobuf hands back bytes for a name that is not UTF-8
            raise UserError(f"{where} has a {kind} name that is not UTF-8 text ({bytes(name)[:40]!r}).")
        if len(name) > MAX_NAME_CHARS:
            raise UserError(f"{where} has a {kind} name of {len(name)} characters ({name[:40]!r}...); "
                            f"names are limited to {MAX_NAME_CHARS}.")
        if _CONTROL.search(name):
            raise UserError(f"{where} has a {kind} name with a control character ({name[:60]!r}); "
                            "rename it.")


def _check_size(name: str, dims: list[int], where: str, kind: str) -> None:
    if any(d < 0 for d in dims):
        raise UserError(f"{kind} {name!r} of {where} declares a negative dimension {dims}.")
    n = 1
    for d in dims:
        n *= d
    if n > MAX_TENSOR_ELEMENTS:
        raise UserError(f"{kind} {name!r} of {where} declares shape {dims} ({n} elements; at most "
                        f"{MAX_TENSOR_ELEMENTS}): refused before allocating it.")


def attr(node: onnx.NodeProto, name: str, default: Any = None) -> Any:
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def attr_str(node: onnx.NodeProto, name: str, default: str) -> str:
    v = attr(node, name, None)
    if v is None:
        return default
    return v.decode() if isinstance(v, bytes) else str(v)


def initializers(model: onnx.ModelProto) -> dict[str, np.ndarray]:
    """Initializers plus the values of Constant nodes, as numpy arrays."""
    out = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Constant" and node.output:
            value = attr(node, "value")
            if value is not None:
                out[node.output[0]] = numpy_helper.to_array(value)
            elif attr(node, "value_float") is not None:
                out[node.output[0]] = np.array(attr(node, "value_float"), dtype=np.float32)
            elif attr(node, "value_floats") is not None:
                out[node.output[0]] = np.array(attr(node, "value_floats"), dtype=np.float32)
            elif attr(node, "value_int") is not None:
                out[node.output[0]] = np.array(attr(node, "value_int"), dtype=np.int64)
            elif attr(node, "value_ints") is not None:
                out[node.output[0]] = np.array(attr(node, "value_ints"), dtype=np.int64)
    return out


def static_shapes(model: onnx.ModelProto) -> dict[str, tuple[int, ...]]:
    """Shapes of every tensor whose dimensions are all known after ONNX shape inference.
    onnx has no shape function for com.microsoft QuantizeLinear/DequantizeLinear (int16
    pairs, quantize --output-bits 16): their outputs take their inputs' shapes, and
    inference runs again past them."""
    inferred = _known_shapes(model)
    pairs = [n for n in model.graph.node if n.domain == "com.microsoft"
             and n.op_type in ("QuantizeLinear", "DequantizeLinear") and n.input and n.output]
    for _ in range(len(pairs)):  # each pass crosses at least one more pair
        shapes = _shapes_of(inferred)
        add = [(n, shapes[n.input[0]]) for n in pairs if n.output[0] not in shapes and n.input[0] in shapes]
        if not add:
            break
        model = _with_value_info(model, add)
        inferred = _known_shapes(model)
    return _shapes_of(inferred)


def _known_shapes(model: onnx.ModelProto) -> onnx.ModelProto:
    try:
        return onnx.shape_inference.infer_shapes(model, strict_mode=False, data_prop=True)
    except Exception:
        return model


def _with_value_info(model: onnx.ModelProto, add) -> onnx.ModelProto:
    out = onnx.ModelProto()
    out.CopyFrom(model)
    for node, shape in add:
        elem = onnx.TensorProto.INT16 if node.op_type == "QuantizeLinear" else onnx.TensorProto.FLOAT
        out.graph.value_info.append(onnx.helper.make_tensor_value_info(node.output[0], elem, list(shape)))
    return out


def _shapes_of(inferred: onnx.ModelProto) -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {}
    for vi in list(inferred.graph.input) + list(inferred.graph.value_info) + list(inferred.graph.output):
        tt = vi.type.tensor_type
        if not tt.HasField("shape"):
            continue
        dims = []
        for d in tt.shape.dim:
            if d.HasField("dim_value") and d.dim_value > 0:
                dims.append(int(d.dim_value))
            else:
                dims = None
                break
        if dims is not None:
            shapes[vi.name] = tuple(dims)
    for init in inferred.graph.initializer:
        shapes[init.name] = tuple(int(d) for d in init.dims)
    return shapes


def graph_inputs(model: onnx.ModelProto) -> list[onnx.ValueInfoProto]:
    """Real inputs: graph inputs that are not initializers (older exporters list both)."""
    inits = {i.name for i in model.graph.initializer}
    return [vi for vi in model.graph.input if vi.name not in inits]


def elem_type(vi: onnx.ValueInfoProto) -> int:
    return vi.type.tensor_type.elem_type


def node_label(node: onnx.NodeProto) -> str:
    return f"{node.op_type} node {node.name!r}" if node.name else f"{node.op_type} node producing {node.output[0]!r}"


def parse_input_shapes(items) -> dict[str, tuple[int, ...]]:
    """--input-shape NAME=1,50,17 (repeatable) -> {NAME: (1, 50, 17)}; UserError on a bad one."""
    out = {}
    for item in items or ():
        name, sep, dims = str(item).partition("=")
        try:
            shape = tuple(int(d) for d in dims.split(","))
        except ValueError:
            shape = ()
        if not sep or not name or not shape or any(d < 1 for d in shape):
            raise UserError(f"--input-shape {item!r} is not NAME=D1,D2,... with positive whole dimensions "
                            "(e.g. window=1,50,17).")
        out[name] = shape
    return out


def set_input_shapes(model: onnx.ModelProto, shapes: dict[str, tuple[int, ...]], source: str = "model") -> onnx.ModelProto:
    """A copy of `model` whose inputs named in `shapes` have those static dimensions (a
    dynamic batch made 1, say); every other tensor's shape is left to shape inference.
    UserError if a name is not an input or a shape disagrees with a static dimension."""
    if not shapes:
        return model
    out = onnx.ModelProto()
    out.CopyFrom(model)
    inputs = {vi.name: vi for vi in graph_inputs(out)}
    for name, shape in shapes.items():
        if name not in inputs:
            raise UserError(f"--input-shape names {name!r}, which is not an input of {source} (its inputs: "
                            f"{sorted(inputs)}).")
        tt = inputs[name].type.tensor_type
        old = [d.dim_value if d.HasField("dim_value") else None for d in tt.shape.dim] if tt.HasField("shape") else None
        if old is not None and (len(old) != len(shape) or any(o is not None and o != n for o, n in zip(old, shape))):
            shown = tuple("?" if o is None else o for o in old)
            raise UserError(f"--input-shape {name}={','.join(map(str, shape))} does not fit input {name!r} of {source}, "
                            f"shaped {shown} (only its dynamic '?' dimensions can be set).")
        tt.ClearField("shape")
        for n in shape:
            tt.shape.dim.add().dim_value = n
    # inferred again from the new input shapes: stale symbolic shapes would disagree
    del out.graph.value_info[:]
    for o in out.graph.output:
        o.type.tensor_type.ClearField("shape")
    return out


def producers_consumers(model: onnx.ModelProto) -> tuple[dict[str, onnx.NodeProto], dict[str, list[onnx.NodeProto]]]:
    """Tensor name -> the node that writes it, and -> the nodes that read it (graph order)."""
    producer = {o: n for n in model.graph.node for o in n.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for n in model.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    return producer, consumers
