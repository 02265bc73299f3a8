"""Training losses of the seed papers. Quaternions are xyzw; poses are [p (3), q (4)].

seed 000: eq. 1 normalization (edgevio.zoo.postprocess), eq. 2-3 geodesic rotation loss,
eq. 4 position MSE, eq. 5 weighted sum. seed 001: eq. 3 pose loss (translation + alpha *
rotation-vector MSE, alpha = 100) and eq. 4 efficiency loss. seed 002 used a cosine
embedding loss on quaternions with the wrong sign (its section V); cosine_quat_loss is the
correct, sign-invariant form. seed 003: MSE(roll) + MSE(pitch).
"""

from __future__ import annotations

import torch

from edgevio.zoo.postprocess import QUAT_EPS, normalize_quaternion


def geodesic_quat_loss(q_raw: torch.Tensor, q_true: torch.Tensor, eps: float = QUAT_EPS) -> torch.Tensor:
    """Mean of 4 arcsin(d/2), d = min(||q - q~||, ||q + q~||) (seed 000 eqs. 1-3), in radians.

    For unit quaternions this is exactly the rotation angle between them. The arcsin
    argument is clamped below 1 so the gradient stays finite at d = 2 (never reached by
    the min, kept for safety) and d is floored so sqrt has a gradient at zero error.
    """
    q = normalize_quaternion(q_raw, eps)
    d_minus = torch.linalg.vector_norm(q_true - q, dim=-1)
    d_plus = torch.linalg.vector_norm(q_true + q, dim=-1)
    d = torch.minimum(d_minus, d_plus)
    return (4.0 * torch.asin(torch.clamp(d / 2.0, max=1.0 - 1e-7))).mean()


def position_mse(p: torch.Tensor, p_true: torch.Tensor) -> torch.Tensor:
    """Mean over samples of ||p - p~||^2 (seed 000 eq. 4), in m^2."""
    return ((p - p_true) ** 2).sum(dim=-1).mean()


def seed000_loss(raw: torch.Tensor, target: torch.Tensor, alpha: float = 1.0, beta: float = 1.0,
                 eps: float = QUAT_EPS) -> tuple[torch.Tensor, dict[str, float]]:
    """alpha L_pos + beta L_rot (seed 000 eq. 5) on raw (B, 7) outputs; also returns the parts."""
    l_pos = position_mse(raw[:, :3], target[:, :3])
    l_rot = geodesic_quat_loss(raw[:, 3:7], target[:, 3:7], eps)
    return alpha * l_pos + beta * l_rot, {"pos": float(l_pos.detach()), "rot": float(l_rot.detach())}


def cosine_quat_loss(q_raw: torch.Tensor, q_true: torch.Tensor, eps: float = QUAT_EPS) -> torch.Tensor:
    """Mean of 1 - |<q^, q>| over normalized quaternions.

    Zero iff the rotations agree (q and -q alike); seed 002's cosine embedding loss
    rewarded |cos| -> 0, i.e. perpendicular quaternions, which is what its section V saw.
    """
    q = normalize_quaternion(q_raw, eps)
    qt = normalize_quaternion(q_true, eps)
    return (1.0 - torch.abs((q * qt).sum(dim=-1))).mean()


def seed001_pose_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float = 100.0) -> torch.Tensor:
    """Seed 001 eq. 3 over (B, S, 6) [translation, rotation vector] sequences.

    1 / (3 (S - 1)) sum_t (||v^_t - v_t||^2 + alpha ||phi^_t - phi_t||^2), averaged over the
    batch; the sum runs over steps 1 .. S-1 (step 0 is the forced-visual initial frame).
    """
    err_t = ((pred[:, 1:, :3] - target[:, 1:, :3]) ** 2).sum(-1)
    err_r = ((pred[:, 1:, 3:6] - target[:, 1:, 3:6]) ** 2).sum(-1)
    s = pred.shape[1]
    return ((err_t + alpha * err_r).sum(dim=1) / (3.0 * (s - 1))).mean()


def seed001_efficiency_loss(decisions: torch.Tensor, penalty: float) -> torch.Tensor:
    """Seed 001 eq. 4: mean over steps 1 .. S-1 of C * d_t (d_t = 1 when vision is used)."""
    return (penalty * decisions[:, 1:]).mean()


def seed001_loss(pred, target, decisions, alpha: float = 100.0, penalty: float = 1.0):
    """Seed 001 eq. 5: L_pose + L_eff."""
    return seed001_pose_loss(pred, target, alpha) + seed001_efficiency_loss(decisions, penalty)


def roll_pitch_loss(roll: torch.Tensor, pitch: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Seed 003 eqs. 1-3: MSE(roll) + MSE(pitch); target (B, 2) = [roll, pitch]."""
    return ((roll.reshape(-1) - target[:, 0]) ** 2).mean() + ((pitch.reshape(-1) - target[:, 1]) ** 2).mean()
