"""Pose post-processing kept out of the deployed graph by default.

The quaternion normalization q / (||q||_2 + eps) (seed 000 eq. 1) needs Sqrt and Div, which
the NPU does not run; `edgevio export` leaves it out unless --with-postprocess is given,
and the host (or the CPU after the NPU) applies this function to the raw output.
Quaternion order is xyzw everywhere in edgevio.
"""

from __future__ import annotations

import numpy as np
import torch

QUAT_EPS = 1e-7  # seed 000 eq. 1 stabilization term


def normalize_quaternion(q: torch.Tensor, eps: float = QUAT_EPS) -> torch.Tensor:
    return q / (torch.linalg.vector_norm(q, dim=-1, keepdim=True) + eps)


def normalize_pose(raw: torch.Tensor, eps: float = QUAT_EPS) -> torch.Tensor:
    """(..., 7) [px, py, pz, qx, qy, qz, qw] raw -> same with a unit quaternion."""
    return torch.cat([raw[..., :3], normalize_quaternion(raw[..., 3:7], eps)], dim=-1)


def normalize_pose_np(raw: np.ndarray, eps: float = QUAT_EPS) -> np.ndarray:
    """numpy twin of normalize_pose for outputs of onnxruntime or the firmware."""
    raw = np.asarray(raw, dtype=np.float64)
    q = raw[..., 3:7]
    return np.concatenate([raw[..., :3], q / (np.linalg.norm(q, axis=-1, keepdims=True) + eps)], axis=-1)
