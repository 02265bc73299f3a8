"""Seed 000 training data ("pose7" task): windows (N, T, 17) -> absolute pose (N, 7).

Sources: "synthetic" (edgevio.data.windows.seed000_dataset; held-out sequences come from a
different seed, so no trajectory is shared) or a directory holding train.npz (and optionally
val.npz) with arrays `window` (N, T, 17, unscaled, previous pose in the last 7 channels)
and `pose` (N, 7, [p, q xyzw]) — the model's input and output names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgevio import fileio
from edgevio.errors import UserError

HELDOUT_SEED_OFFSET = 1_000_003  # held-out synthetic sequences: another seed stream


@dataclass
class PoseWindows:
    train_x: np.ndarray
    train_y: np.ndarray
    val_x: np.ndarray
    val_y: np.ndarray
    description: str


def synthetic_heldout(num_sequences: int, seed: int, T: int, duration_s: float = 20.0) -> dict:
    from edgevio.data.windows import seed000_dataset

    return seed000_dataset(num_sequences, seed + HELDOUT_SEED_OFFSET, duration_s=duration_s, T=T)


def load_pose_windows(source: str, seed: int, T: int, num_sequences: int, val_sequences: int,
                      duration_s: float = 20.0) -> PoseWindows:
    if source == "synthetic":
        from edgevio.data.windows import seed000_dataset

        tr = seed000_dataset(num_sequences, seed, duration_s=duration_s, T=T)
        va = synthetic_heldout(val_sequences, seed, T, duration_s)
        return PoseWindows(tr["inputs"], tr["targets"], va["inputs"], va["targets"],
                           f"synthetic: {num_sequences} train / {val_sequences} held-out sequences (seed {seed})")
    root = Path(source)
    if not root.is_dir():
        raise UserError(f"--data {source} is neither 'synthetic' nor a directory.")
    tr = _read_split(root / "train.npz", T)
    if (root / "val.npz").is_file():
        va = _read_split(root / "val.npz", T)
    else:  # last 10 % as validation: windows are stored in time order
        n_val = max(1, len(tr[0]) // 10)
        va = (tr[0][-n_val:], tr[1][-n_val:])
        tr = (tr[0][:-n_val], tr[1][:-n_val])
    return PoseWindows(tr[0], tr[1], va[0], va[1], f"{root}: {len(tr[0])} train / {len(va[0])} validation windows")


def _read_split(path: Path, T: int) -> tuple[np.ndarray, np.ndarray]:
    arrays = fileio.read_npz(path, "training data")
    for key in ("window", "pose"):
        if key not in arrays:
            raise UserError(f"training data file {path} lacks the array '{key}'.")
    x, y = arrays["window"].astype(np.float32), arrays["pose"].astype(np.float32)
    if x.ndim != 3 or x.shape[1] != T or x.shape[2] != 17:
        raise UserError(f"training data file {path}: 'window' has shape {x.shape}, expected (N, {T}, 17).")
    if y.shape != (len(x), 7):
        raise UserError(f"training data file {path}: 'pose' has shape {y.shape}, expected ({len(x)}, 7).")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise UserError(f"training data file {path} contains NaN or Inf.")
    return x, y
