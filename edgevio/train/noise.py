"""Noise on the previous-pose input channels during auto-regressive training (seed 000).

At inference the model is fed its own previous output; training on clean ground truth
makes it trust that input too much (exposure bias). Each batch therefore perturbs the
previous pose, in physical units before scaling: position by N(0, sigma_pos) per axis,
orientation by a rotation of N(0, sigma_angle) about a uniformly random axis. The same
perturbation is applied to every row of a window (the pose is repeated on each row).
"""

from __future__ import annotations

import math

import torch


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw,
                        aw * bw - ax * bx - ay * by - az * bz], dim=-1)


def perturb_pose(pose: torch.Tensor, sigma_pos_m: float, sigma_angle_deg: float,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, 7) [p, q xyzw] -> perturbed copy; q stays unit and keeps its hemisphere."""
    b = pose.shape[0]
    p = pose[:, :3] + sigma_pos_m * torch.randn(b, 3, generator=generator, dtype=pose.dtype)
    axis = torch.randn(b, 3, generator=generator, dtype=pose.dtype)
    axis = axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp_min(1e-12)
    angle = math.radians(sigma_angle_deg) * torch.randn(b, 1, generator=generator, dtype=pose.dtype)
    dq = torch.cat([axis * torch.sin(angle / 2), torch.cos(angle / 2)], dim=-1)
    q = _quat_mul(pose[:, 3:7], dq)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.cat([p, q], dim=-1)


def perturb_windows(windows: torch.Tensor, sigma_pos_m: float, sigma_angle_deg: float,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, T, C) unscaled windows whose last 7 channels are the previous pose."""
    if sigma_pos_m <= 0 and sigma_angle_deg <= 0:
        return windows
    noisy = perturb_pose(windows[:, -1, -7:], sigma_pos_m, sigma_angle_deg, generator)
    out = windows.clone()
    out[:, :, -7:] = noisy[:, None, :]
    return out
