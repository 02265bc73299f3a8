"""Umeyama alignment of an estimated trajectory onto a reference (evo's -a / -a -s).

umeyama() follows Umeyama (1991) exactly as evo.core.geometry.umeyama_alignment does, so
aligned errors match evo to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory
from edgevio.errors import UserError

ALIGN_MODES = ("se3", "sim3", "none")


@dataclass(frozen=True)
class Alignment:
    rotation: np.ndarray      # (3,3)
    translation: np.ndarray   # (3,)
    scale: float


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares (R, t, s) with y ~ s R x + t for (N,3) point sets x (est), y (ref)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N,3) arrays, got {x.shape} and {y.shape}")
    if len(x) < 3:
        raise UserError(f"alignment needs at least 3 matched poses, got {len(x)}.")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    sigma_x = np.mean(np.sum(xc * xc, axis=1))
    cov = yc.T @ xc / len(x)
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise UserError("alignment is degenerate: the matched positions are (nearly) collinear.")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1  # reflection guard
    r = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s) / sigma_x) if with_scale else 1.0
    t = my - c * r @ mx
    return Alignment(r, t, c)


def align(est: Trajectory, ref: Trajectory, mode: str = "se3") -> tuple[Trajectory, Alignment]:
    """est moved onto ref by the Umeyama fit of its positions: p' = s R p + t, R' = R R_est."""
    if mode not in ALIGN_MODES:
        raise UserError(f"alignment {mode!r} is not one of {', '.join(ALIGN_MODES)}.")
    if mode == "none":
        return est, Alignment(np.eye(3), np.zeros(3), 1.0)
    a = umeyama(est.positions, ref.positions, with_scale=(mode == "sim3"))
    p = a.scale * est.positions @ a.rotation.T + a.translation
    q = geometry.quat_mul(geometry.rotmat_to_quat(a.rotation)[None], est.quats_xyzw)
    return Trajectory(est.timestamps, p, q), a
