"""seed000_dataset / IO / horizon windows, the scaler and calibration export."""

import json

import numpy as np
import pytest

from edgevio import fileio
from edgevio.data import geometry, synthetic
from edgevio.data.windows import (SEED000_CHANNELS, StandardScaler, events_to_slots, export_calibration,
                                  horizon_dataset, imu_odometry_dataset, seed000_dataset,
                                  tumvie_seed000_windows)
from edgevio.errors import UserError


@pytest.fixture(scope="module")
def ds():
    return seed000_dataset(2, seed=5, duration_s=4.0, T=50, stride=10)


def test_seed000_shapes_and_dtypes(ds):
    n = len(ds["inputs"])
    assert ds["inputs"].shape == (n, 50, 17) and ds["inputs"].dtype == np.float32
    assert ds["targets"].shape == (n, 7) and ds["targets"].dtype == np.float32
    assert ds["sequence_ids"].shape == (n,) and set(ds["sequence_ids"]) == {0, 1}
    assert ds["channels"] == SEED000_CHANNELS and len(SEED000_CHANNELS) == 17
    # 4 s at 200 Hz = 801 samples; windows end at 59, 69, ..., 799 -> 75 per sequence
    assert n == 2 * 75


def test_seed000_pose_channels_are_previous_target(ds):
    x, y, ids = ds["inputs"], ds["targets"], ds["sequence_ids"]
    same = ids[1:] == ids[:-1]
    # Auto-regressive contract: the pose channels of window k are the target of window k-1.
    np.testing.assert_array_equal(x[1:, :, 10:][same], np.repeat(y[:-1][same][:, None], 50, 1))
    np.testing.assert_allclose(np.linalg.norm(y[:, 3:], axis=1), 1.0, atol=1e-6)


def test_seed000_targets_match_ground_truth(ds):
    gt = ds["gt_trajectories"][1]
    sel = ds["sequence_ids"] == 1
    idx = np.searchsorted(gt.timestamps, ds["timestamps"][sel])
    np.testing.assert_allclose(ds["targets"][sel][:, :3], gt.positions[idx], atol=1e-5)


def test_seed000_event_channels(ds):
    ev = ds["inputs"][..., :4]
    valid = ev[..., 3] != 0
    assert valid.mean() > 0.5           # a textured plane in motion fires in most slots
    assert set(np.unique(ev[..., 3])) <= {-1.0, 0.0, 1.0}
    t = ev[..., 2][valid]
    assert t.min() >= 0 and t.max() <= 5000  # microseconds within the 5 ms slot
    assert ev[..., 0].max() < 64 and ev[..., 1].max() < 48


def test_seed000_deterministic_and_prefix_stable(ds):
    again = seed000_dataset(1, seed=5, duration_s=4.0)
    first = ds["sequence_ids"] == 0
    np.testing.assert_array_equal(again["inputs"], ds["inputs"][first])
    other = seed000_dataset(1, seed=6, duration_s=4.0)
    assert not np.array_equal(other["inputs"], again["inputs"])


def test_prev_pose_noise_only_perturbs_inputs():
    clean = seed000_dataset(1, seed=1, duration_s=2.0)
    noisy = seed000_dataset(1, seed=1, duration_s=2.0, prev_pose_noise=(0.05, 0.02))
    np.testing.assert_array_equal(clean["targets"], noisy["targets"])
    np.testing.assert_array_equal(clean["inputs"][..., :10], noisy["inputs"][..., :10])
    d = noisy["prev_pose"][:, :3] - clean["prev_pose"][:, :3]
    assert 0.02 < d.std() < 0.1


def test_imu_odometry_relative_pose():
    d = imu_odometry_dataset(1, seed=0, duration_s=3.0, T=100, stride=50, imu_noise=None)
    assert d["inputs"].shape[1:] == (6, 100)
    dq = d["targets"][:, 3:]
    assert np.all(dq[:, 3] >= 0)
    np.testing.assert_allclose(geometry.so3_exp(d["targets_rotvec"][:, 3:]), dq, atol=1e-5)
    # Integrating the noiseless gyro over the window gives the relative rotation target.
    g = d["inputs"][0, :3].T.astype(np.float64)
    q = np.array([0, 0, 0, 1.0])
    for k in range(len(g) - 1):
        q = geometry.quat_mul(q, geometry.so3_exp(0.5 * (g[k] + g[k + 1]) / 200.0))
    err = geometry.quat_angle(geometry.quat_mul(geometry.quat_conj(q), dq[0].astype(np.float64)))
    assert err < 1e-3


def test_horizon_dataset():
    d = horizon_dataset(6, seed=0, size=32)
    assert d["inputs"].shape == (6, 1, 32, 64) and d["targets"].shape == (6, 2)
    img = d["inputs"][:, 0]
    # Sky (top rows) is brighter than sea (bottom rows) when the rig is near level.
    assert np.all(img[:, :4].mean(axis=(1, 2)) > img[:, -4:].mean(axis=(1, 2)))
    # Pitching the nose down (positive pitch) shows more sea in the forward view and tilts
    # the horizon in the side view; roll does the converse.
    rng = np.random.default_rng(0)
    deg = np.deg2rad
    im = synthetic.render_horizon_pairs(deg([0, 0, 10, 0]), deg([0, 10, 0, -10]), rng, size=32, noise_std=0.0)
    sky = (im > 0.55).mean(axis=(2, 3))   # fraction of sky per (image, camera)
    assert abs(sky[0, 0] - 0.5) < 0.05 and abs(sky[0, 1] - 0.5) < 0.05
    assert sky[1, 0] < sky[0, 0] - 0.1 < sky[3, 0] - 0.2
    assert abs(sky[1, 1] - sky[0, 1]) < 0.05     # pitch barely changes the 90-deg view's sky area
    # Positive roll (right side down) tips the left-looking camera up: more sky...
    assert sky[2, 1] > 0.6
    left, right = im[2, 0, :, :8], im[2, 0, :, -8:]
    # ...and raises the horizon on the right of the forward view.
    assert (left > 0.55).mean() - (right > 0.55).mean() > 0.1


def test_scaler_roundtrip_and_save(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (100, 5, 4)).astype(np.float32)
    x[..., 3] = 7.0  # constant channel must not divide by zero
    s = StandardScaler().fit(x)
    z = s.transform(x)
    np.testing.assert_allclose(z[..., :3].reshape(-1, 3).mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z[..., :3].reshape(-1, 3).std(0), 1, atol=1e-4)
    assert np.all(z[..., 3] == 0)
    np.testing.assert_allclose(s.inverse_transform(z), x, rtol=1e-5, atol=1e-5)
    for name in ("s.npz", "s.json"):
        s.save(tmp_path / name)
        t = StandardScaler.load(tmp_path / name)
        np.testing.assert_array_equal(t.mean, s.mean)
        np.testing.assert_array_equal(t.scale, s.scale)
    with pytest.raises(ValueError):
        s.transform(np.zeros((2, 3)))
    (tmp_path / "bad.json").write_text(json.dumps({"mean": [0.0]}))
    with pytest.raises(UserError, match="bad.json"):
        StandardScaler.load(tmp_path / "bad.json")


def test_export_calibration(tmp_path):
    x = np.arange(40, dtype=np.float64).reshape(10, 2, 2)
    n = export_calibration(tmp_path / "calib.npz", "input", x, max_samples=4, seed=1)
    got = fileio.read_npz(tmp_path / "calib.npz")
    assert n == 4 and list(got) == ["input"]
    assert got["input"].dtype == np.float32 and got["input"].shape == (4, 2, 2)
    assert all(any(np.array_equal(g, r) for r in x) for g in got["input"])
    with pytest.raises(UserError):
        export_calibration(tmp_path / "c.npz", "input", np.array([np.nan]))


def test_events_to_slots_uniform_pick_inside_slot():
    rng = np.random.default_rng(0)
    t_us = np.sort(rng.integers(0, 100_000, 3000))
    x, y = rng.integers(0, 640, 3000), rng.integers(0, 480, 3000)
    p = rng.integers(0, 2, 3000)  # TUM-VIE 0/1 polarity
    ends = np.arange(1, 21) * 0.005
    ends[5] = 0.5   # a slot far past the stream: empty
    slots, valid = events_to_slots(t_us, x, y, p, ends, np.random.default_rng(1))
    assert not valid[5] and np.all(slots[5] == 0)
    for k in np.nonzero(valid)[0]:
        start = round(ends[k] * 1e6) - 5000
        cand = np.nonzero((t_us > start) & (t_us <= round(ends[k] * 1e6)))[0]
        hit = [i for i in cand if x[i] == slots[k, 0] and y[i] == slots[k, 1] and t_us[i] - start == slots[k, 2]]
        assert hit and slots[k, 3] == (1 if p[hit[0]] else -1)
    # Uniform over the slot's events: the mean pick position is near the middle.
    many = [events_to_slots(t_us, x, y, p, [0.05], np.random.default_rng(s))[0][0, 2] for s in range(400)]
    assert 2000 < np.mean(many) < 3000


def test_tumvie_windows_from_written_files(tmp_path):
    h5py = pytest.importorskip("h5py", reason="h5py is a runtime dependency; pip install h5py")  # noqa: F841
    from edgevio.data import loaders

    seq = synthetic.generate_sequence("spiral", seed=2, duration_s=3.0)
    tr, imu = seq.motion.trajectory, seq.imu
    _, ev = synthetic.simulate_events(seq.model, tr.timestamps, seq.camera, seq.texture,
                                      np.random.default_rng(0), full_stream=True)
    loaders.write_tumvie_events(tmp_path / "s-events_left.h5", loaders.Events(ev.x, ev.y, ev.t_us, ev.p))
    loaders.write_tumvie_imu(tmp_path / "imu_data.txt", loaders.ImuTable(imu.timestamps, imu.gyro, imu.accel))
    # 120 Hz mocap at the start and the end only, as TUM-VIE records it.
    t_mc = np.arange(0, 3.0, 1 / 120)
    t_mc = t_mc[(t_mc < 1.0) | (t_mc > 2.0)]
    loaders.write_tumvie_mocap(tmp_path / "mocap_data.txt", tr.interpolate(t_mc))
    w = tumvie_seed000_windows(tmp_path / "s-events_left.h5", tmp_path / "imu_data.txt",
                               tmp_path / "mocap_data.txt", T=50, stride=10)
    ts = w["timestamps"]
    assert len(ts) > 20 and not np.any((ts > 1.0) & (ts < 2.0 + 0.05))
    # Targets agree with the true trajectory (mocap interpolation error only).
    gt = tr.interpolate(ts)
    np.testing.assert_allclose(w["targets"][:, :3], gt.positions, atol=2e-3)
    np.testing.assert_allclose(w["inputs"][:, -1, 4:7], imu.gyro[np.searchsorted(tr.timestamps, ts - 1e-9)], atol=1e-5)
    assert (w["inputs"][..., 3] != 0).mean() > 0.9


def test_dead_reckoning_baseline_on_dataset(ds):
    from edgevio.metrics.dead_reckoning import seed000_baseline
    from edgevio.metrics.evaluate import evaluate_trajectories

    gt, est = seed000_baseline(ds, 1)
    np.testing.assert_array_equal(gt.positions.astype(np.float32), ds["targets"][ds["sequence_ids"] == 1][:, :3])
    rep = evaluate_trajectories(gt, est, align="none")
    assert 0.02 < rep["ate_rmse_m"] < 0.5   # 4 s of noisy, biased IMU: drifts, but not wildly
