"""Training losses (seed 000 eqs. 1-5, seed 001 eqs. 3-5, cosine, seed 003) and pose noise."""

import math

import numpy as np
import pytest
import torch

from edgevio.train import losses
from edgevio.train.noise import perturb_pose, perturb_windows


def _quat(axis, angle):
    axis = torch.tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    return torch.cat([axis * math.sin(angle / 2), torch.tensor([math.cos(angle / 2)], dtype=torch.float64)])


@pytest.mark.parametrize("angle", [0.01, 0.3, 1.0, 2.5])
def test_geodesic_loss_is_the_rotation_angle_and_sign_invariant(angle):
    q_true = _quat([0, 0, 1], 0.4)[None]
    q_est = torch.tensor([[0.0, 0.0, math.sin(0.2), math.cos(0.2)]], dtype=torch.float64)
    # rotate the estimate by `angle` about x
    from edgevio.train.noise import _quat_mul

    q_est = _quat_mul(q_est, _quat([1, 0, 0], angle)[None])
    for sign in (1.0, -1.0):
        for scale in (1.0, 3.7):  # eq. 1 normalizes the raw output first
            loss = losses.geodesic_quat_loss(sign * scale * q_est, q_true)
            assert float(loss) == pytest.approx(angle, rel=1e-5)


def test_geodesic_loss_has_a_gradient_near_zero_error():
    q = torch.tensor([[0.1, 0.2, 0.3, 0.9]], requires_grad=True)
    loss = losses.geodesic_quat_loss(q, (q.detach() + torch.tensor([[1e-3, 0, 0, 0]])))
    loss.backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_seed000_loss_weights_position_and_rotation():
    target = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]])
    raw = torch.tensor([[1.0, 2.0, 5.0, 0.0, 0.0, 0.0, 2.0]])  # 2 m off in z, same rotation
    total, parts = losses.seed000_loss(raw, target, alpha=3.0, beta=2.0)
    assert parts["pos"] == pytest.approx(4.0) and parts["rot"] == pytest.approx(0.0, abs=1e-3)
    assert float(total) == pytest.approx(12.0, abs=2e-3)


def test_cosine_loss_is_zero_when_aligned_and_one_when_perpendicular():
    q = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    assert float(losses.cosine_quat_loss(q, q)) == pytest.approx(0.0, abs=1e-6)
    assert float(losses.cosine_quat_loss(-2 * q, q)) == pytest.approx(0.0, abs=1e-6)  # same rotation
    perp = torch.tensor([[1.0, 0.0, 0.0, 0.0]])  # 180 deg away: the worst case
    assert float(losses.cosine_quat_loss(perp, q)) == pytest.approx(1.0)
    # gradient descent on it moves towards the target, not to a perpendicular quaternion
    est = torch.tensor([[0.3, 0.1, 0.0, 0.8]], requires_grad=True)
    opt = torch.optim.SGD([est], lr=0.2)
    for _ in range(200):
        opt.zero_grad()
        losses.cosine_quat_loss(est, q).backward()
        opt.step()
    assert float(losses.cosine_quat_loss(est.detach(), q)) < 1e-3


def test_seed001_pose_and_efficiency_losses_by_hand():
    pred = torch.zeros(1, 3, 6)
    target = torch.zeros(1, 3, 6)
    target[0, 1, 0] = 1.0     # 1 m translation error at step 1
    target[0, 2, 3] = 0.1     # 0.1 rad rotation error at step 2
    target[0, 0, :] = 9.0     # step 0 is not counted
    expected = (1.0 + 100 * 0.01) / (3 * 2)
    assert float(losses.seed001_pose_loss(pred, target)) == pytest.approx(expected)
    d = torch.tensor([[1.0, 1.0, 0.0]])
    assert float(losses.seed001_efficiency_loss(d, penalty=0.5)) == pytest.approx(0.25)
    assert float(losses.seed001_loss(pred, target, d, penalty=0.5)) == pytest.approx(expected + 0.25)


def test_roll_pitch_loss_is_the_sum_of_two_mse():
    t = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    roll, pitch = torch.tensor([[1.0], [5.0]]), torch.tensor([[2.0], [3.0]])
    assert float(losses.roll_pitch_loss(roll, pitch, t)) == pytest.approx(2.0 + 0.5)


def test_pose_noise_has_the_requested_spread_and_keeps_unit_quaternions():
    g = torch.Generator().manual_seed(0)
    pose = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]]).repeat(20000, 1)
    noisy = perturb_pose(pose, 0.05, 4.0, g)
    assert noisy[:, :3].sub(pose[:, :3]).std().item() == pytest.approx(0.05, rel=0.05)
    angle = 2 * torch.atan2(noisy[:, 3:6].norm(dim=1), noisy[:, 6].abs())
    assert math.degrees(angle.pow(2).mean().sqrt().item()) == pytest.approx(4.0, rel=0.05)
    assert torch.allclose(noisy[:, 3:].norm(dim=1), torch.ones(20000), atol=1e-5)


def test_window_noise_touches_only_the_pose_channels_and_all_rows_alike():
    w = torch.randn(8, 50, 17)
    w[:, :, -7:] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    out = perturb_windows(w, 0.1, 2.0, torch.Generator().manual_seed(1))
    assert torch.equal(out[:, :, :10], w[:, :, :10])
    assert not torch.equal(out[:, :, -7:], w[:, :, -7:])
    assert torch.equal(out[:, :1, -7:].expand(-1, 50, -1), out[:, :, -7:])
    assert perturb_windows(w, 0.0, 0.0) is w
