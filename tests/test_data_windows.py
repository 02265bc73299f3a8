"""seed000_dataset / IO / horizon windows, the scaler and calibration export."""

import json

import numpy as np
import pytest

from edgevio import fileio
from edgevio.data import geometry, synthetic
from edgevio.data.windows import (SEED000_CHANNELS, StandardScaler, export_calibration,
                                  horizon_dataset, imu_odometry_dataset, seed000_dataset)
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
    assert abs(sky[2, 1] - 0.5) > 0.1            # roll shifts the side view's horizon...
    left, right = im[2, 0, :, :8], im[2, 0, :, -8:]
    assert abs((left > 0.55).mean() - (right > 0.55).mean()) > 0.1  # ...and tilts the forward one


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
