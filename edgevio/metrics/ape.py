"""Absolute pose errors of time-associated, aligned trajectories (evo's APE).

ATE: ||p_est - p_ref|| per pose (m). ARE: rotation angle of R_est^-1 R_ref per pose (deg).
"""

from __future__ import annotations

import numpy as np

from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory


def _check_pair(ref: Trajectory, est: Trajectory) -> None:
    if len(ref) != len(est):
        raise ValueError(f"trajectories must be associated first ({len(ref)} vs {len(est)} poses)")


def ate_errors(ref: Trajectory, est: Trajectory) -> np.ndarray:
    _check_pair(ref, est)
    return np.linalg.norm(est.positions - ref.positions, axis=1)


def are_errors_deg(ref: Trajectory, est: Trajectory) -> np.ndarray:
    _check_pair(ref, est)
    dq = geometry.quat_mul(geometry.quat_conj(est.quats_xyzw), ref.quats_xyzw)
    return np.rad2deg(geometry.quat_angle(dq))


def rmse(e: np.ndarray) -> float:
    e = np.asarray(e, dtype=np.float64)
    return float(np.sqrt(np.mean(e * e))) if len(e) else float("nan")


def ate_rmse(ref: Trajectory, est: Trajectory) -> float:
    return rmse(ate_errors(ref, est))


def are_rmse_deg(ref: Trajectory, est: Trajectory) -> float:
    return rmse(are_errors_deg(ref, est))
