"""The model zoo's registry: names -> builders with their paper figures and I/O specs.

Each model class exposes `input_spec` (list of (name, shape) with batch 1), `output_names`
and, for pose regressors whose normalization is host post-processing, `forward_raw`.
Residual pose models also declare `output_kind = "pose_increment"`, `forward_increment`
(the deployed graph), `deploy_output_names` and `compose` (the host's part).
Sizes are computed on the meta device, so listing the zoo allocates no weights.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Any, Callable

from edgevio.errors import UserError


@dataclass(frozen=True)
class ZooEntry:
    name: str
    builder: Callable[..., Any]
    kwargs: dict[str, Any]
    seed: str                    # which paper in shared/seeds/ (e.g. "000")
    summary: str
    paper: dict[str, Any] = field(default_factory=dict)  # figures the paper states
    deploy: bool = False         # exported graph is expected to hold NPU-legal ops only
    task: str | None = None      # training task (edgevio.train.tasks), None = no CLI training

    def build(self, init_seed: int = 0, **overrides: Any):
        """Instantiate with the registered kwargs; weights drawn from `init_seed`.

        Seeded so a zoo model (and hence its exported ONNX) is the same on every call;
        the global torch RNG is left as it was.
        """
        import torch

        kw = dict(self.kwargs)
        kw.update(overrides)
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(init_seed)
                return self.builder(**kw)
        except TypeError as exc:
            raise UserError(f"model {self.name} does not accept these arguments ({exc}).") from None


_REGISTRY: dict[str, ZooEntry] = {}


def register(name: str, builder: Callable[..., Any], **fields: Any) -> None:
    if name in _REGISTRY:
        raise ValueError(f"zoo model {name} registered twice")
    _REGISTRY[name] = ZooEntry(name=name, builder=builder, **fields)


def names() -> list[str]:
    return sorted(_REGISTRY)


def entry(name: str) -> ZooEntry:
    try:
        return _REGISTRY[name]
    except KeyError:
        close = difflib.get_close_matches(name, names(), n=1)
        hint = f" (did you mean {close[0]}?)" if close else " (see `edgevio zoo`)"
        raise UserError(f"unknown zoo model {name!r}{hint}.") from None


def get(name: str, init_seed: int = 0, **overrides: Any):
    """Build zoo model `name` with its registered kwargs, overridden by `overrides`."""
    return entry(name).build(init_seed, **overrides)


def model_stats(model) -> dict[str, int]:
    """Parameter count, float32 bytes and an int8 deployment estimate of `model`.

    float_bytes counts every floating tensor of the state dict (BatchNorm statistics too,
    as a Keras/TF weights file does). int8_bytes assumes the ST scheme: int8 weights,
    int32 biases, BatchNorm folded to one int8 scale and shift per channel, running
    statistics gone.
    """
    from torch import nn

    params = sum(p.numel() for p in model.parameters())
    float_bytes = sum(t.numel() * 4 for t in model.state_dict().values() if t.is_floating_point())
    int8_bytes = 0
    for mod in model.modules():
        for pname, p in mod.named_parameters(recurse=False):
            if isinstance(mod, nn.modules.batchnorm._BatchNorm):
                int8_bytes += p.numel()
            elif "bias" in pname:
                int8_bytes += 4 * p.numel()
            else:
                int8_bytes += p.numel()
    return {"params": params, "float_bytes": float_bytes, "int8_bytes": int8_bytes}


def describe(name: str, **overrides: Any) -> dict[str, Any]:
    """Sizes and I/O of a zoo model, computed on the meta device (no weights allocated)."""
    import torch

    e = entry(name)
    with torch.device("meta"):
        model = e.build(**overrides)
    kw = dict(e.kwargs)
    kw.update(overrides)
    return {
        "name": e.name,
        "seed": e.seed,
        "summary": e.summary,
        "kwargs": _jsonable(kw),
        "inputs": [{"name": n, "shape": list(s)} for n, s in model.input_spec],
        "outputs": list(model.output_names),
        # what the exported graph outputs: the increment for models the host composes
        "deploy_outputs": list(getattr(model, "deploy_output_names", model.output_names)),
        "output_kind": getattr(model, "output_kind", "pose"),
        "deploy": e.deploy,
        "task": e.task,
        "paper": dict(e.paper),
        **model_stats(model),
    }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj
