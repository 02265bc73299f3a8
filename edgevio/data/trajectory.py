"""The pose-trajectory container every loader, generator and metric speaks.

A Trajectory is timestamps (s, float64, strictly increasing), positions (N,3) in metres and
orientations as unit quaternions in **xyzw** order (body-to-world, as TUM files store them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgevio.data import geometry


@dataclass(frozen=True)
class Trajectory:
    timestamps: np.ndarray      # (N,) seconds
    positions: np.ndarray       # (N, 3) metres, world frame
    quats_xyzw: np.ndarray      # (N, 4) unit quaternions, xyzw, body -> world

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        p = np.asarray(self.positions, dtype=np.float64)
        q = np.asarray(self.quats_xyzw, dtype=np.float64)
        if p.shape != (len(t), 3) or q.shape != (len(t), 4):
            raise ValueError(f"trajectory shapes disagree: t {t.shape}, p {p.shape}, q {q.shape}")
        object.__setattr__(self, "timestamps", t)
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "quats_xyzw", geometry.quat_normalize(q) if len(t) else q)

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def quats_wxyz(self) -> np.ndarray:
        return geometry.xyzw_to_wxyz(self.quats_xyzw)

    def matrices(self) -> np.ndarray:
        """(N,4,4) SE(3) poses (body -> world)."""
        return geometry.se3_matrices(self.positions, self.quats_xyzw)

    def subset(self, idx) -> "Trajectory":
        return Trajectory(self.timestamps[idx], self.positions[idx], self.quats_xyzw[idx])

    def path_lengths(self) -> np.ndarray:
        """Cumulative travelled distance (m) at each pose, starting at 0."""
        steps = np.linalg.norm(np.diff(self.positions, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def interpolate(self, t: np.ndarray) -> "Trajectory":
        """Poses at times t (inside [t0, t_end]): linear in position, slerp in rotation."""
        t = np.asarray(t, dtype=np.float64)
        if len(self) < 2 or np.any(t < self.timestamps[0]) or np.any(t > self.timestamps[-1]):
            raise ValueError("interpolation times must lie within the trajectory's time span")
        i = np.clip(np.searchsorted(self.timestamps, t, side="right") - 1, 0, len(self) - 2)
        t0, t1 = self.timestamps[i], self.timestamps[i + 1]
        u = (t - t0) / (t1 - t0)
        p = self.positions[i] + u[:, None] * (self.positions[i + 1] - self.positions[i])
        q = geometry.quat_slerp(self.quats_xyzw[i], self.quats_xyzw[i + 1], u)
        return Trajectory(t, p, q)

    @staticmethod
    def from_matrices(timestamps: np.ndarray, T: np.ndarray) -> "Trajectory":
        T = np.asarray(T, dtype=np.float64)
        return Trajectory(timestamps, T[:, :3, 3], geometry.rotmat_to_quat(T[:, :3, :3]))
