"""Roll/pitch error statistics in degrees, as seed 003 (DC-DOES) reports them.

Errors are est - ref wrapped to [-180, 180); MAE = mean|e|, RMSE = sqrt(mean e^2),
STD = standard deviation of the signed errors (spread around their mean, i.e. not biased
by a constant offset, which MAE and RMSE already show).
"""

from __future__ import annotations

import numpy as np

from edgevio.data import geometry


def angle_errors_deg(ref_deg: np.ndarray, est_deg: np.ndarray) -> np.ndarray:
    e = np.asarray(est_deg, dtype=np.float64) - np.asarray(ref_deg, dtype=np.float64)
    return (e + 180.0) % 360.0 - 180.0


def attitude_metrics(ref_roll_pitch_deg: np.ndarray, est_roll_pitch_deg: np.ndarray) -> dict:
    """(N,2) [roll, pitch] arrays in degrees -> {'roll': {mae, rmse, std}, 'pitch': {...}}."""
    ref = np.asarray(ref_roll_pitch_deg, dtype=np.float64).reshape(-1, 2)
    est = np.asarray(est_roll_pitch_deg, dtype=np.float64).reshape(-1, 2)
    if ref.shape != est.shape or len(ref) == 0:
        raise ValueError(f"roll/pitch arrays must be non-empty and equal in shape ({ref.shape} vs {est.shape})")
    out = {}
    for k, name in enumerate(("roll", "pitch")):
        e = angle_errors_deg(ref[:, k], est[:, k])
        out[name] = {"mae_deg": float(np.mean(np.abs(e))), "rmse_deg": float(np.sqrt(np.mean(e * e))),
                     "std_deg": float(np.std(e))}
    return out


def roll_pitch_from_quats(q_xyzw: np.ndarray) -> np.ndarray:
    """(N,2) ZYX roll and pitch in degrees of xyzw quaternions."""
    return np.rad2deg(geometry.quat_to_euler(q_xyzw)[:, :2])
