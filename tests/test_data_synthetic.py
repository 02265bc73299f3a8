"""Synthetic generator: determinism, kinematic/IMU consistency, events, frames."""

import numpy as np
import pytest

from edgevio.data import geometry, synthetic
from edgevio.metrics import ape
from edgevio.metrics.dead_reckoning import integrate_imu


def test_geometry_roundtrips():
    rng = np.random.default_rng(0)
    q = geometry.quat_normalize(rng.normal(size=(200, 4)))
    R = geometry.quat_to_rotmat(q)
    q2 = geometry.rotmat_to_quat(R)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", q, q2)), 1.0, atol=1e-12)
    v = rng.normal(size=(200, 3))
    np.testing.assert_allclose(geometry.quat_rotate(q, v), np.einsum("nij,nj->ni", R, v), atol=1e-12)
    rv = rng.uniform(-1, 1, (200, 3)) * 1.5
    np.testing.assert_allclose(geometry.so3_log(geometry.so3_exp(rv)), rv, atol=1e-12)
    e = np.stack([rng.uniform(-3, 3, 200), rng.uniform(-1.5, 1.5, 200), rng.uniform(-3, 3, 200)], 1)
    np.testing.assert_allclose(geometry.quat_to_euler(geometry.quat_from_euler(*e.T)), e, atol=1e-9)
    # xyzw <-> wxyz puts w where each format expects it
    assert geometry.xyzw_to_wxyz(np.array([1, 2, 3, 4]))[0] == 4
    np.testing.assert_array_equal(geometry.wxyz_to_xyzw(geometry.xyzw_to_wxyz(q)), q)


@pytest.mark.parametrize("shape", synthetic.SHAPES)
def test_same_seed_same_arrays(shape):
    a = synthetic.generate_sequence(shape, seed=4, duration_s=1.0)
    b = synthetic.generate_sequence(shape, seed=4, duration_s=1.0)
    c = synthetic.generate_sequence(shape, seed=5, duration_s=1.0)
    for x, y in [(a.motion.trajectory.positions, b.motion.trajectory.positions),
                 (a.imu.accel, b.imu.accel), (a.imu.gyro, b.imu.gyro),
                 (a.events.t_us, b.events.t_us), (a.events.x, b.events.x)]:
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.motion.trajectory.positions, c.motion.trajectory.positions)


@pytest.mark.parametrize("shape", synthetic.SHAPES)
def test_noiseless_imu_integrates_back_to_trajectory(shape):
    # Integration from the initial state only: any inconsistency between the IMU model
    # (frame, gravity sign, gyro frame) and the trajectory shows up as metres of drift.
    _, m = synthetic.generate_motion(shape, 10.0, 200.0, seed=2)
    imu = synthetic.simulate_imu(m, None)
    tr = m.trajectory
    est, v = integrate_imu(imu.timestamps, imu.gyro, imu.accel, tr.positions[0], m.velocity[0], tr.quats_xyzw[0])
    assert ape.ate_errors(tr, est).max() < 0.01          # < 1 cm after 10 s
    assert ape.are_errors_deg(tr, est).max() < 0.01
    np.testing.assert_allclose(v, m.velocity, atol=5e-3)


def test_dead_reckoning_is_second_order_and_noise_drifts():
    _, m = synthetic.generate_motion("figure_eight", 10.0, 200.0, seed=1)
    _, m2 = synthetic.generate_motion("figure_eight", 10.0, 400.0, seed=1)
    errs = []
    for mm in (m, m2):
        imu = synthetic.simulate_imu(mm, None)
        tr = mm.trajectory
        est, _ = integrate_imu(imu.timestamps, imu.gyro, imu.accel, tr.positions[0], mm.velocity[0], tr.quats_xyzw[0])
        errs.append(ape.ate_errors(tr, est)[-1])
    assert errs[1] < errs[0] / 3  # halving dt cuts the error ~4x
    imu = synthetic.simulate_imu(m, synthetic.ImuNoise(), np.random.default_rng(0))
    tr = m.trajectory
    noisy, _ = integrate_imu(imu.timestamps, imu.gyro, imu.accel, tr.positions[0], m.velocity[0], tr.quats_xyzw[0])
    assert ape.ate_rmse(tr, noisy) > 20 * errs[0]  # biases make the baseline drift


def test_imu_at_rest_reads_gravity_up():
    level = synthetic.TrajectoryModel("still", lambda t: np.tile([0.0, 0.0, 2.0], (len(t), 1)),
                                      lambda t: np.zeros((len(t), 3)))
    m = synthetic.sample_motion(level, np.arange(10) / 200.0)
    np.testing.assert_allclose(m.specific_force, np.tile([0, 0, synthetic.GRAVITY], (10, 1)), atol=1e-6)
    np.testing.assert_allclose(m.gyro, 0.0, atol=1e-9)


def test_imu_noise_statistics():
    _, m = synthetic.generate_motion("circle", 50.0, 200.0, seed=0)
    noise = synthetic.ImuNoise(gyro_bias_walk=0.0, accel_bias_walk=0.0, gyro_bias_init=0.0, accel_bias_init=0.0)
    imu = synthetic.simulate_imu(m, noise, np.random.default_rng(0))
    # white noise std = density * sqrt(rate)
    assert np.std(imu.gyro - m.gyro) == pytest.approx(noise.gyro_noise_density * np.sqrt(200), rel=0.05)
    assert np.std(imu.accel - m.specific_force) == pytest.approx(noise.accel_noise_density * np.sqrt(200), rel=0.05)
    walk = synthetic.simulate_imu(m, synthetic.ImuNoise(gyro_bias_init=0.0), np.random.default_rng(0))
    assert np.all(walk.gyro_bias[0] != walk.gyro_bias[-1])


def test_trajectories_stay_above_plane_and_plausible():
    for i, shape in enumerate(synthetic.SHAPES):
        _, m = synthetic.generate_motion(shape, 20.0, 50.0, seed=i)
        assert m.trajectory.positions[:, 2].min() > 1.0
        rp = np.abs(geometry.quat_to_euler(m.trajectory.quats_xyzw)[:, :2])
        assert rp.max() < np.deg2rad(45)   # seed 004's bound for the down-facing camera
        speed = np.linalg.norm(m.velocity, axis=1)
        assert 0.1 < speed.mean() < 5.0


def test_events_follow_brightness_changes():
    seq = synthetic.generate_sequence("sine", seed=0, duration_s=1.0)
    model, tr = seq.model, seq.motion.trajectory
    slots, stream = synthetic.simulate_events(model, tr.timestamps, seq.camera, seq.texture,
                                              np.random.default_rng(0), full_stream=True)
    assert stream is not None and len(stream.t_us) == slots.count.sum() > 1000
    assert np.all(np.diff(stream.t_us) >= 0) and set(np.unique(stream.p)) == {-1, 1}
    # Summing each pixel's events x threshold reproduces its net log-brightness change to
    # within one threshold (the unfired remainder).
    p, q = model.pose(tr.timestamps[[0, -1]])
    L = synthetic.render_log_intensity(p, q, seq.camera, seq.texture)
    net = np.zeros(seq.camera.width * seq.camera.height)
    np.add.at(net, stream.y.astype(int) * seq.camera.width + stream.x, stream.p * 0.2)
    assert np.all(np.abs((L[1] - L[0]) - net) < 0.2 + 1e-4)
    # The slot reduction keeps one event of each non-empty slot, inside that slot.
    v = slots.valid
    assert np.array_equal(v, slots.count > 0)
    t_us = np.round(tr.timestamps * 1e6)
    k = np.nonzero(v)[0]
    assert np.all(slots.t_us[k] >= t_us[k - 1] - 1) and np.all(slots.t_us[k] <= t_us[k] + 1)


def test_still_camera_fires_no_events():
    still = synthetic.TrajectoryModel("still", lambda t: np.tile([0.0, 0.0, 2.0], (len(t), 1)),
                                      lambda t: np.zeros((len(t), 3)))
    tex = synthetic.PlaneTexture.random(np.random.default_rng(0))
    slots, _ = synthetic.simulate_events(still, np.arange(50) / 200.0, synthetic.Camera(), tex, np.random.default_rng(0))
    assert slots.count.sum() == 0 and not slots.valid.any()


def test_frames_show_the_texture_moving():
    seq = synthetic.generate_sequence("circle", seed=0, duration_s=0.5)
    f = synthetic.render_frames(seq.model, np.array([0.0, 0.0, 0.5]), seq.camera, seq.texture)
    assert f.shape == (3, 48, 64) and f.dtype == np.uint8
    assert np.array_equal(f[0], f[1]) and f[0].std() > 5
    assert np.abs(f[2].astype(int) - f[0]).mean() > 3
