"""IMU-only dead reckoning: the baseline a learned odometry model has to beat.

Integrates gyro and accelerometer from a known initial state (p0, v0, q0 xyzw) in a z-up
world with gravity (0, 0, -g): orientation by the trapezoidal body rate
q_{k+1} = q_k exp((w_k + w_{k+1}) dt / 2), velocity and position by the trapezoidal rule on
world acceleration a = R f + g (exact for piecewise-linear acceleration). Errors grow
quadratically with time with real (biased, noisy) IMUs; with noiseless readings it
reproduces the trajectory to second order in dt.
"""

from __future__ import annotations

import numpy as np

from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory


def integrate_imu(timestamps: np.ndarray, gyro: np.ndarray, accel: np.ndarray, p0, v0, q0_xyzw,
                  gravity: float = 9.81, gyro_bias=None, accel_bias=None) -> tuple[Trajectory, np.ndarray]:
    """Trajectory at the IMU stamps and (N,3) world velocities."""
    t = np.asarray(timestamps, dtype=np.float64)
    w = np.asarray(gyro, dtype=np.float64) - (0 if gyro_bias is None else np.asarray(gyro_bias))
    f = np.asarray(accel, dtype=np.float64) - (0 if accel_bias is None else np.asarray(accel_bias))
    n = len(t)
    dt = np.diff(t)
    steps = geometry.so3_exp(0.5 * (w[:-1] + w[1:]) * dt[:, None])
    q = np.empty((n, 4))
    q[0] = geometry.quat_normalize(np.asarray(q0_xyzw, dtype=np.float64))
    # Sequential by nature; plain float math keeps the 4-number product cheap per step.
    x, y, z, qw = q[0]
    for k in range(n - 1):
        bx, by, bz, bw = steps[k]
        x, y, z, qw = (qw * bx + x * bw + y * bz - z * by, qw * by - x * bz + y * bw + z * bx,
                       qw * bz + x * by - y * bx + z * bw, qw * bw - x * bx - y * by - z * bz)
        if k % 64 == 63:  # renormalize occasionally against round-off drift
            s = (x * x + y * y + z * z + qw * qw) ** -0.5
            x, y, z, qw = x * s, y * s, z * s, qw * s
        q[k + 1] = (x, y, z, qw)
    a = geometry.quat_rotate(q, f) + np.array([0.0, 0.0, -gravity])
    v = np.empty((n, 3))
    v[0] = v0
    v[1:] = np.asarray(v0, dtype=np.float64) + np.cumsum(0.5 * (a[:-1] + a[1:]) * dt[:, None], axis=0)
    dp = v[:-1] * dt[:, None] + (a[:-1] / 3.0 + a[1:] / 6.0) * dt[:, None] ** 2
    p = np.empty((n, 3))
    p[0] = p0
    p[1:] = np.asarray(p0, dtype=np.float64) + np.cumsum(dp, axis=0)
    return Trajectory(t, p, q), v


def seed000_baseline(dataset: dict, sequence_id: int) -> tuple[Trajectory, Trajectory]:
    """(ground truth, dead reckoning) at the window-end stamps of one sequence of a
    windows.seed000_dataset, started from the true initial state: the pair to pass to
    edgevio.metrics.evaluate.evaluate_trajectories next to a model's own prediction."""
    imu = dataset["imu"][sequence_id]
    gt = dataset["gt_trajectories"][sequence_id]
    est, _ = integrate_imu(imu.timestamps, imu.gyro, imu.accel, gt.positions[0],
                           dataset["initial_velocity"][sequence_id], gt.quats_xyzw[0])
    stamps = dataset["timestamps"][dataset["sequence_ids"] == sequence_id]
    idx = np.searchsorted(imu.timestamps, stamps)
    return gt.subset(idx), est.subset(idx)
