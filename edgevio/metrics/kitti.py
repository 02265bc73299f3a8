"""KITTI odometry t_rel (%) and r_rel (deg/100 m), as the KITTI devkit computes them.

For every first frame in steps of 10 and every segment length in 100..800 m (by ground-truth
path length), the last frame is the first one further than that length along the path; the
error is (P_f^-1 P_l)^-1 (G_f^-1 G_l). Errors are divided by the segment length and averaged
over all segments. No alignment (the devkit does none).
"""

from __future__ import annotations

import numpy as np

from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory

KITTI_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


def kitti_segment_errors(ref: Trajectory, est: Trajectory, lengths=KITTI_LENGTHS,
                         step: int = 10) -> np.ndarray:
    """(M, 3) rows [length m, t_err (fraction), r_err (rad/m)] over all valid segments."""
    if len(ref) != len(est):
        raise ValueError(f"trajectories must have equal length ({len(ref)} vs {len(est)} poses)")
    dist = ref.path_lengths()
    G, P = ref.matrices(), est.matrices()
    rows = []
    for first in range(0, len(ref), step):
        for length in lengths:
            # devkit: first frame with dist > dist[first] + length
            last = int(np.searchsorted(dist, dist[first] + length, side="right"))
            if last >= len(ref):
                continue
            dG = geometry.se3_inverse(G[first]) @ G[last]
            dP = geometry.se3_inverse(P[first]) @ P[last]
            E = geometry.se3_inverse(dP) @ dG
            # devkit rotationError: acos(clip((trace - 1) / 2))
            d = np.clip(0.5 * (np.trace(E[:3, :3]) - 1.0), -1.0, 1.0)
            rows.append((length, np.linalg.norm(E[:3, 3]) / length, np.arccos(d) / length))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def kitti_metrics(ref: Trajectory, est: Trajectory, lengths=KITTI_LENGTHS, step: int = 10) -> dict:
    """{'t_rel_pct', 'r_rel_deg_per_100m', 'segments'}; the means are None without segments."""
    seg = kitti_segment_errors(ref, est, lengths, step)
    if len(seg) == 0:
        return {"t_rel_pct": None, "r_rel_deg_per_100m": None, "segments": 0}
    return {"t_rel_pct": float(np.mean(seg[:, 1]) * 100.0),
            "r_rel_deg_per_100m": float(np.rad2deg(np.mean(seg[:, 2])) * 100.0),
            "segments": int(len(seg))}
