"""The data a trial trains, calibrates and is scored on.

Synthetic (the default): the training and validation windows of `edgevio train --data
synthetic` (same seeds, so the best configuration's `train` command line sees the same
data), generated once per window length into a cache directory that every worker and
trial reads (`train --data DIR`); the held-out scoring sequences come from a third seed
stream, never trained or pruned on. With `--data DIR` (train.npz [val.npz], DESIGN section
3) the trials train on DIR and are scored on its validation windows.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from edgevio import fileio
from edgevio.train.heldout import HELDOUT_SEED_OFFSET

SCORE_SEED_OFFSET = 2 * HELDOUT_SEED_OFFSET  # held-out scoring sequences: neither train nor validation


def synthetic_dir(cache: Path, seq_len: int, num_sequences: int, val_sequences: int, duration_s: float,
                  seed: int) -> Path:
    """A directory with train.npz / val.npz of seed-000 windows (written once, atomically)."""
    from edgevio.data.windows import seed000_dataset

    d = cache / f"T{seq_len}_n{num_sequences}_v{val_sequences}_d{duration_s:g}_s{seed}"
    if (d / "val.npz").is_file():
        return d
    d.mkdir(parents=True, exist_ok=True)
    for name, n, s in (("train", num_sequences, seed), ("val", val_sequences, seed + HELDOUT_SEED_OFFSET)):
        ds = seed000_dataset(n, s, duration_s=duration_s, T=seq_len)
        fileio.write_npz(d / f"{name}.npz", {"window": ds["inputs"].astype(np.float32),
                                             "pose": ds["targets"].astype(np.float32)})
    return d


@functools.lru_cache(maxsize=4)
def heldout_sequences(num_sequences: int, seed: int, seq_len: int, duration_s: float) -> dict:
    from edgevio.data.windows import seed000_dataset

    return seed000_dataset(num_sequences, seed + SCORE_SEED_OFFSET, duration_s=duration_s, T=seq_len)


@functools.lru_cache(maxsize=4)
def calibration_windows(data_dir: Path, n: int, seed: int) -> np.ndarray:
    """n training windows (unscaled), picked at random: the int8 model's calibration set.
    Kept per directory: every trial of a window length reads the same (read-only) set."""
    x = fileio.read_npz(data_dir / "train.npz", "training data")["window"]
    pick = np.random.default_rng(seed).permutation(len(x))[:n]
    windows = x[np.sort(pick)]
    windows.flags.writeable = False
    return windows


def validation_arrays(data_dir: Path, checkpoint: Path) -> tuple[np.ndarray, np.ndarray]:
    """(windows, poses) of DIR's validation set as `train` split it for the checkpoint's
    model (its task's load: val.npz, else the last 10 % of train.npz)."""
    from edgevio.train.checkpoint import load_checkpoint, model_from_checkpoint
    from edgevio.train.loop import TrainConfig
    from edgevio.train.tasks import TASKS

    ckpt = load_checkpoint(checkpoint)
    split = TASKS[ckpt["task"]].load(str(data_dir), model_from_checkpoint(ckpt, checkpoint), TrainConfig(data=str(data_dir)))
    return split.val_x, split.val_y
