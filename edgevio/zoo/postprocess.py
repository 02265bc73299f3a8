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


# Host-side composition of a pose-increment graph's output (edgevio.output_kind =
# "pose_increment" in the ONNX metadata): the NPU computes the increment, the host adds it
# to the previous absolute pose in float, so the int8 output's LSB is a fraction of one
# step's motion instead of a fraction of the whole trajectory's extent.
#   "body":  p = p_prev + out[0:3];  q = q_prev + q_prev * out[3:7]  (Hamilton, xyzw; out[3:7]
#            is the body-frame rotation increment minus the identity)
#   "world": pose = prev + out
COMPOSE_MODES = ("body", "world")


def compose_metadata(mode: str) -> dict:
    """The JSON recorded as edgevio.compose in an increment graph's metadata."""
    if mode not in COMPOSE_MODES:
        raise ValueError(f"no pose composition for mode {mode!r}")
    rules = {"body": {"position": "p = p_prev + out[0:3]",
                      "quaternion": "q = q_prev + q_prev * out[3:7] (Hamilton product, xyzw)"},
             "world": {"position": "p = p_prev + out[0:3]", "quaternion": "q = q_prev + out[3:7]"}}[mode]
    return {"mode": mode, **rules, "prev_pose": "the previous absolute pose [p, q xyzw] (the window's last 7 "
            "channels before scaling)", "then": "q /= (||q||_2 + 1e-7)"}


def _quat_mul_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def compose_pose(prev: torch.Tensor, increment: torch.Tensor, mode: str, quat_product=None) -> torch.Tensor:
    """(..., 7) previous absolute pose + (..., 7) increment -> (..., 7) raw absolute pose (torch).

    `quat_product` (a blocks.QuaternionProduct) computes the Hamilton product of "body" as
    the model's own graph did; without it an elementwise product is used.
    """
    if mode == "world":
        return prev + increment
    if mode != "body":
        raise ValueError(f"no pose composition for mode {mode!r}")
    q_prev, dq = prev[..., 3:7], increment[..., 3:7]
    if quat_product is None:
        from edgevio.train.noise import _quat_mul as quat_product
    return torch.cat([prev[..., :3] + increment[..., :3], q_prev + quat_product(q_prev, dq)], dim=-1)


def compose_pose_np(prev: np.ndarray, increment: np.ndarray, mode: str) -> np.ndarray:
    """numpy twin of compose_pose, in float64: the host side of a pose-increment graph."""
    prev, inc = np.asarray(prev, np.float64), np.asarray(increment, np.float64)
    if mode == "world":
        return prev + inc
    if mode != "body":
        raise ValueError(f"no pose composition for mode {mode!r}")
    q_prev = prev[..., 3:7]
    return np.concatenate([prev[..., :3] + inc[..., :3], q_prev + _quat_mul_np(q_prev, inc[..., 3:7])], axis=-1)


def composer_from_metadata(meta: dict[str, str]):
    """A host compose(prev, out) -> raw pose for an ONNX whose metadata says it outputs an
    increment (edgevio.output_kind = pose_increment), None for an absolute-pose graph."""
    import json

    if meta.get("edgevio.output_kind", "pose") != "pose_increment":
        return None
    mode = json.loads(meta["edgevio.compose"])["mode"]
    return lambda prev, out: compose_pose_np(prev, out, mode)


def onnx_composer(path):
    """composer_from_metadata of the ONNX file at `path`."""
    import onnx

    return composer_from_metadata({p.key: p.value for p in onnx.load(str(path)).metadata_props})
