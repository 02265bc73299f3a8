"""Relative pose error at a fixed frame delta (evo's RPE, consecutive pairs 0-d, d-2d, ...).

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


def rpe_errors(ref: Trajectory, est: Trajectory, delta: int = 1,
               all_pairs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair (translation m, rotation deg) errors."""
    if len(ref) != len(est):
        raise ValueError(f"trajectories must be associated first ({len(ref)} vs {len(est)} poses)")
    i, j = pair_indices(len(ref), delta, all_pairs)
    Q, P = ref.matrices(), est.matrices()
    dQ = geometry.se3_inverse(Q[i]) @ Q[j]
    dP = geometry.se3_inverse(P[i]) @ P[j]
    E = geometry.se3_inverse(dQ) @ dP
    return np.linalg.norm(E[:, :3, 3], axis=1), np.rad2deg(geometry.rotmat_angle(E[:, :3, :3]))
