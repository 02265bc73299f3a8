"""Relative pose error at a fixed delta, in frames or metres (evo's RPE, consecutive pairs).

Frames: pairs (0, d), (d, 2d), ... Metres: evo's rule, walking the path and starting a new
pair each time the travelled distance since the last pair start reaches d; like evo, the path
is the estimate's unless pairs_from_reference is set.

E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with Q the reference and P the estimate (TUM RGB-D
benchmark notation); the translation error is ||t(E)||, the rotation error angle(R(E)).
"""

from __future__ import annotations

import numpy as np

from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory


def pair_indices(n: int, delta: int, all_pairs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    if delta < 1:
        raise ValueError(f"RPE delta must be >= 1 frame, got {delta}")
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return i, i + delta
    ids = np.arange(0, n, delta)
    return ids[:-1], ids[1:]


def pair_indices_by_path(positions: np.ndarray, delta_m: float) -> tuple[np.ndarray, np.ndarray]:
    if delta_m <= 0:
        raise ValueError(f"RPE delta must be > 0 m, got {delta_m}")
    steps = np.linalg.norm(np.diff(np.asarray(positions, dtype=np.float64), axis=0), axis=1)
    ids = [0]
    acc = 0.0
    # Sequential with resets, summed in evo's order so float ties break identically.
    for k, step in enumerate(steps.tolist(), start=1):
        acc += step
        if acc >= delta_m:
            ids.append(k)
            acc = 0.0
    ids = np.asarray(ids, dtype=int)
    return ids[:-1], ids[1:]


def rpe_errors(ref: Trajectory, est: Trajectory, delta: float = 1, all_pairs: bool = False,
               unit: str = "f", pairs_from_reference: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair (translation m, rotation deg) errors; unit 'f' (frames) or 'm' (metres)."""
    if len(ref) != len(est):
        raise ValueError(f"trajectories must be associated first ({len(ref)} vs {len(est)} poses)")
    if unit == "f":
        if int(delta) != delta:
            raise ValueError(f"RPE delta in frames must be an integer, got {delta}")
        i, j = pair_indices(len(ref), int(delta), all_pairs)
    elif unit == "m":
        if all_pairs:
            raise ValueError("all_pairs is only supported for a delta in frames")
        i, j = pair_indices_by_path((ref if pairs_from_reference else est).positions, delta)
    else:
        raise ValueError(f"RPE delta unit must be 'f' or 'm', got {unit!r}")
    Q, P = ref.matrices(), est.matrices()
    dQ = geometry.se3_inverse(Q[i]) @ Q[j]
    dP = geometry.se3_inverse(P[i]) @ P[j]
    E = geometry.se3_inverse(dQ) @ dP
    return np.linalg.norm(E[:, :3, 3], axis=1), np.rad2deg(geometry.rotmat_angle(E[:, :3, :3]))
