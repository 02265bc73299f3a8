"""Timestamp association of two trajectories, matching evo.core.sync.associate_trajectories.

evo starts from the trajectory with fewer poses so none of its poses is lost, and pairs each
of its stamps with the nearest stamp of the other within max_diff (ties go to the earlier).
"""

from __future__ import annotations

import numpy as np

from edgevio.data.trajectory import Trajectory
from edgevio.errors import UserError


def matching_indices(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = 0.01,
                     offset_2: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i1, i2) of nearest-stamp matches of stamps_1 in stamps_2 (+offset_2)."""
    s1 = np.asarray(stamps_1, dtype=np.float64)
    s2 = np.asarray(stamps_2, dtype=np.float64) + offset_2
    if len(s1) == 0 or len(s2) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    if np.any(np.diff(s2) < 0):
        d = np.abs(s2[None, :] - s1[:, None])
        j = np.argmin(d, axis=1)
        ok = d[np.arange(len(s1)), j] <= max_diff
        return np.nonzero(ok)[0], j[ok]
    in_range = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
    ub = np.minimum(np.searchsorted(s2, s1, side="right"), len(s2) - 1)
    diff_ub = s2[ub] - s1
    diff_lb = np.where(ub > 0, s1 - s2[np.maximum(ub - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    j = np.where(take_ub, ub, ub - 1)
    return np.nonzero(ok)[0], j[ok]


def associate(ref: Trajectory, est: Trajectory, max_diff: float = 0.01,
              offset: float = 0.0) -> tuple[Trajectory, Trajectory]:
    """Synchronized copies (ref, est) with equal length; offset is added to est's stamps."""
    est_longer = len(est) > len(ref)
    short, long_ = (ref, est) if est_longer else (est, ref)
    i_s, i_l = matching_indices(short.timestamps, long_.timestamps, max_diff,
                                offset if est_longer else -offset)
    if len(i_s) == 0:
        raise UserError(f"no matching timestamps between reference and estimate within "
                        f"max_diff={max_diff} s (offset {offset} s).")
    short, long_ = short.subset(i_s), long_.subset(i_l)
    return (short, long_) if est_longer else (long_, short)
