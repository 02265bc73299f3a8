"""PyTorch -> ONNX export of zoo models and checkpoints, with an onnxruntime parity check.

The exported graph is the deployment graph: batch 1, static shapes, opset >= 17, eval
mode, BatchNorm folded (into the preceding Conv/Linear where there is one, otherwise into
a constant per-channel Mul + Add), and no pose post-processing unless asked: the
quaternion normalization (Sqrt, Div) runs on the host. A model that declares a pose
increment (output_kind "pose_increment", seed 000's residual variants) exports only the
increment graph (forward_increment): the host composes the absolute pose in float
(edgevio.zoo.postprocess.compose_pose_np), as the metadata edgevio.output_kind and
edgevio.compose say, so the int8 output spans one step's motion, not the trajectory. Bytes are deterministic: the same
model and options give the same file (no timestamps, no paths; metadata is sorted JSON).
Uses the TorchScript exporter (dynamo=False): the dynamo one needs onnxscript.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edgevio import __version__, fileio
from edgevio.errors import CheckFailed, UserError

MIN_OPSET = 17
PARITY_TOL = 1e-4

# Ops the Neural-ART NPU runs (REFERENCE.md section 1) that an int8 QDQ quantizer handles.
# MatMul/Gemm additionally need a constant second operand (checked per node).
NPU_OPS = frozenset({
    "Conv", "Gemm", "MatMul", "Add", "Sub", "Mul", "Relu", "Clip", "LeakyRelu", "PRelu", "HardSwish",
    "Sigmoid", "Tanh", "Max", "Min", "Concat", "Pad", "Reshape", "Flatten", "Transpose", "Squeeze",
    "Unsqueeze", "AveragePool", "MaxPool", "GlobalAveragePool", "GlobalMaxPool", "ReduceMean",
})


@dataclass
class LoadedModel:
    model: Any                     # torch.nn.Module in eval mode
    name: str                      # zoo name
    kwargs: dict[str, Any]
    source: str                    # "zoo" or the checkpoint path
    scaler: dict[str, list[float]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def load(spec: str | Path) -> LoadedModel:
    """A zoo name, or a checkpoint written by `edgevio train` (.pt)."""
    from edgevio import zoo

    spec_s = str(spec)
    if spec_s in zoo.names():
        model = zoo.get(spec_s)
        model.eval()
        return LoadedModel(model, spec_s, dict(zoo.entry(spec_s).kwargs), "zoo")
    path = Path(spec_s)
    if path.suffix == ".pt" or path.exists():
        from edgevio.train.checkpoint import load_checkpoint, model_from_checkpoint

        ckpt = load_checkpoint(path)
        model = model_from_checkpoint(ckpt, path)
        model.eval()
        return LoadedModel(model, ckpt["model"], dict(ckpt["kwargs"]), str(path), ckpt.get("scaler"),
                           {"epoch": ckpt.get("epoch"), "step": ckpt.get("step")})
    zoo.entry(spec_s)  # raises the unknown-name UserError with a suggestion
    raise AssertionError("unreachable")


def deploy_form(model):
    """Eval-mode copy with BatchNorm folded into the previous Conv/Linear or into Mul + Add."""
    import torch
    from torch import nn

    from edgevio.zoo.blocks import ChannelAffine

    model = copy.deepcopy(model).eval()
    bn_types = (nn.BatchNorm1d, nn.BatchNorm2d)
    with torch.no_grad():
        for parent in list(model.modules()):
            if isinstance(parent, nn.Sequential):
                keys = list(parent._modules)
                for a, b in zip(keys, keys[1:]):
                    prev, bn = parent._modules[a], parent._modules[b]
                    if isinstance(bn, bn_types) and isinstance(prev, (nn.Conv1d, nn.Conv2d, nn.Linear)):
                        parent._modules[a] = _fold_into(prev, bn)
                        parent._modules[b] = nn.Identity()
            for key, child in list(parent._modules.items()):
                if isinstance(child, bn_types):
                    parent._modules[key] = ChannelAffine.from_batchnorm(child)
    return model


def _fold_into(layer, bn):
    import torch

    inv = torch.rsqrt(bn.running_var + bn.eps)
    scale = (bn.weight if bn.affine else torch.ones_like(inv)) * inv
    shift = (bn.bias if bn.affine else torch.zeros_like(inv)) - bn.running_mean * scale
    fused = copy.deepcopy(layer)
    fused.weight.copy_(layer.weight * scale.reshape((-1,) + (1,) * (layer.weight.dim() - 1)))
    bias = layer.bias if layer.bias is not None else torch.zeros_like(shift)
    fused.bias = torch.nn.Parameter(bias * scale + shift)
    return fused


def example_inputs(model, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {name: rng.standard_normal(shape).astype(np.float32) for name, shape in model.input_spec}


def to_onnx(loaded: LoadedModel, opset: int = MIN_OPSET, with_postprocess: bool = False) -> tuple[bytes, Any]:
    """Serialize `loaded` to deterministic ONNX bytes; returns (bytes, exported torch module)."""
    import onnx
    import torch

    if opset < MIN_OPSET:
        raise UserError(f"--opset {opset} is too old: edgevio exports opset {MIN_OPSET} or newer.")
    try:  # a private constant: without it the exporter's own error stands
        from torch.onnx._constants import ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET as newest
    except ImportError:
        newest = opset
    if opset > newest:  # refused here: the exporter would print its whole graph before failing
        raise UserError(f"--opset {opset} is newer than this PyTorch's ONNX exporter writes (up to {newest}).")
    model = deploy_form(loaded.model)
    has_raw = hasattr(model, "forward_raw")
    increment = output_kind(model, with_postprocess) == "pose_increment"
    if increment:
        model.forward = model.forward_increment  # the NPU's part; the host composes the pose
    elif has_raw and not with_postprocess:
        model.forward = model.forward_raw  # on the private deploy copy: trace the raw pose
    output_names = list(model.deploy_output_names if increment else model.output_names)
    module = model
    feeds = example_inputs(model)
    args = tuple(torch.from_numpy(feeds[n]) for n, _ in model.input_spec)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        try:
            torch.onnx.export(module, args, buf, dynamo=False, opset_version=opset,
                              input_names=[n for n, _ in model.input_spec],
                              output_names=output_names, do_constant_folding=True)
        except Exception as exc:  # e.g. an opset the exporter does not know
            raise UserError(f"cannot export {loaded.name} at opset {opset}: {str(exc).splitlines()[0]}") from None
    proto = onnx.load_from_string(buf.getvalue())
    _drop_identities(proto)
    proto.producer_name, proto.producer_version, proto.doc_string = "edgevio", __version__, ""
    proto.graph.name = loaded.name
    meta = {
        "edgevio.model": loaded.name,
        "edgevio.kwargs": json.dumps(loaded.kwargs, sort_keys=True),
        "edgevio.postprocess": "included" if (with_postprocess or not has_raw) else
        "host: pose[3:7] /= (||pose[3:7]||_2 + 1e-7)",
    }
    if has_raw:
        meta["edgevio.quaternion_order"] = "xyzw"
        meta["edgevio.output_kind"] = "pose_increment" if increment else "pose"
    if increment:
        meta["edgevio.compose"] = json.dumps(model.compose_metadata(), sort_keys=True)
        meta["edgevio.postprocess"] = ("host: compose with the previous pose (edgevio.compose), "
                                       "then pose[3:7] /= (||pose[3:7]||_2 + 1e-7)")
    if loaded.scaler is not None:
        meta["edgevio.input_scaler"] = json.dumps(loaded.scaler, sort_keys=True)
    del proto.metadata_props[:]
    for k in sorted(meta):
        proto.metadata_props.add(key=k, value=meta[k])
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString(deterministic=True), module


def output_kind(model, with_postprocess: bool = False) -> str:
    """"pose_increment" when the exported graph of `model` is its increment part
    (forward_increment; the host composes the pose), else "pose" (or the model's outputs).

    A model declares the split by an output_kind property; --with-postprocess exports the
    whole absolute, normalized pose in the graph instead.
    """
    if with_postprocess or not hasattr(model, "forward_increment"):
        return "pose"
    return getattr(model, "output_kind", "pose")


def _drop_identities(proto) -> None:
    """Remove the Identity nodes the exporter adds for equal-valued constants.

    Two untrained BatchNorms fold to identical scale/shift tensors; the exporter then
    aliases one to the other through an Identity, an op the NPU table does not list.
    """
    graph_outputs = {o.name for o in proto.graph.output}
    alias = {}
    keep = []
    for n in proto.graph.node:
        if n.op_type == "Identity" and n.output[0] not in graph_outputs:
            alias[n.output[0]] = alias.get(n.input[0], n.input[0])
        else:
            keep.append(n)
    for n in keep:
        for i, name in enumerate(n.input):
            if name in alias:
                n.input[i] = alias[name]
    del proto.graph.node[:]
    proto.graph.node.extend(keep)


def run_parity(onnx_bytes: bytes, module, feeds: dict[str, np.ndarray]) -> float:
    """Max |torch - onnxruntime| over every output for the same inputs."""
    import onnxruntime as ort
    import torch

    so = ort.SessionOptions()
    # one example batch: onnxruntime's default pool (a thread per core, spin-waiting between
    # ops) only burns the cores other work needs, and one thread keeps the figure the same
    # on every machine
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(onnx_bytes, so, providers=["CPUExecutionProvider"])
    ort_out = sess.run(None, feeds)
    with torch.no_grad():
        ref = module(*[torch.from_numpy(feeds[i.name]) for i in sess.get_inputs()])
    ref = ref if isinstance(ref, (tuple, list)) else (ref,)
    return max(float(np.max(np.abs(r.numpy().astype(np.float64) - o.astype(np.float64))))
               for r, o in zip(ref, ort_out))


def non_npu_nodes(proto) -> list[str]:
    """Nodes outside NPU_OPS, or MatMul/Gemm whose second operand is computed at run time."""
    consts = {i.name for i in proto.graph.initializer}
    consts |= {o for n in proto.graph.node if n.op_type == "Constant" for o in n.output}
    bad = []
    for n in proto.graph.node:
        if n.op_type == "Constant":
            continue
        if n.op_type not in NPU_OPS:
            bad.append(f"{n.name or n.op_type} ({n.op_type})")
        elif n.op_type in ("MatMul", "Gemm") and n.input[1] not in consts:
            bad.append(f"{n.name or n.op_type} ({n.op_type} of two runtime tensors)")
    return bad


def export(spec: str | Path, output: str | Path, opset: int = MIN_OPSET, with_postprocess: bool = False,
           tol: float = PARITY_TOL) -> dict[str, Any]:
    """Export, parity-check and write atomically; returns the report (raises CheckFailed)."""
    import onnx

    loaded = load(spec)
    data, module = to_onnx(loaded, opset, with_postprocess)
    feeds = example_inputs(loaded.model)
    diff = run_parity(data, module, feeds)
    proto = onnx.load_from_string(data)
    from edgevio import zoo

    report = {
        "model": loaded.name,
        "source": loaded.source,
        "output": str(output),
        "opset": opset,
        "postprocess": with_postprocess or not hasattr(loaded.model, "forward_raw"),
        "output_kind": output_kind(loaded.model, with_postprocess),
        "inputs": [{"name": i.name, "shape": [d.dim_value for d in i.type.tensor_type.shape.dim]}
                   for i in proto.graph.input],
        "outputs": [{"name": o.name, "shape": [d.dim_value for d in o.type.tensor_type.shape.dim]}
                    for o in proto.graph.output],
        "op_types": dict(sorted(Counter(n.op_type for n in proto.graph.node).items())),
        "non_npu_nodes": non_npu_nodes(proto),
        "deploy": zoo.entry(loaded.name).deploy,
        "max_abs_diff": diff,
        "tolerance": tol,
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        **zoo.model_stats(loaded.model),
    }
    if not diff <= tol:  # also catches NaN
        raise CheckFailed(f"onnxruntime output of {loaded.name} differs from PyTorch by {diff:.3g} (> {tol:g}); "
                          f"{output} not written.")
    fileio.write_bytes(output, data)
    return report
