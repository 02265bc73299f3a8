"""Training checkpoints: one .pt file holding everything to resume or export.

Contents (plain dicts, lists, numbers, strings and tensors, so torch.load works with
weights_only=True): format tag, zoo model name and kwargs, state_dict, optimizer state,
input scaler (mean/scale lists), epoch and step counters, RNG states, config, history.
Written atomically (BytesIO + fileio.write_bytes): an interrupted save keeps the last one.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from edgevio import fileio
from edgevio.errors import UserError

FORMAT = "edgevio-checkpoint/1"


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    import torch

    buf = io.BytesIO()
    torch.save({"format": FORMAT, **payload}, buf)
    fileio.write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    import torch

    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist.")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle/zip errors come in many types
        raise UserError(f"checkpoint {path} is not a readable torch file ({exc.__class__.__name__}).") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UserError(f"checkpoint {path} was not written by `edgevio train` (no {FORMAT} tag).")
    for key in ("model", "kwargs", "state_dict"):
        if key not in ckpt:
            raise UserError(f"checkpoint {path} lacks its '{key}' entry.")
    return ckpt


def model_from_checkpoint(ckpt: dict[str, Any], path: str | Path = "checkpoint"):
    from edgevio import zoo

    model = zoo.get(ckpt["model"], **ckpt["kwargs"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise UserError(f"checkpoint {path} does not fit model {ckpt['model']} ({first}).") from None
    return model
