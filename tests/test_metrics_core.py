"""Metric definitions on cases with known answers (no evo needed)."""

import numpy as np
import pytest

from edgevio.data import geometry, synthetic
from edgevio.data.trajectory import Trajectory
from edgevio.errors import UserError
from edgevio.metrics import ape, rpe
from edgevio.metrics.align import align, umeyama
from edgevio.metrics.associate import associate, matching_indices
from edgevio.metrics.attitude import attitude_metrics, roll_pitch_from_quats
from edgevio.metrics.evaluate import evaluate_trajectories
from edgevio.metrics.kitti import kitti_metrics, kitti_segment_errors


def _traj(seed=0, n=300):
    _, m = synthetic.generate_motion("random", n / 50.0, 50.0, seed=seed)
    return m.trajectory


def _transform(tr, R, t, s):
    return Trajectory(tr.timestamps, s * tr.positions @ R.T + t,
                      geometry.quat_mul(geometry.rotmat_to_quat(R)[None], tr.quats_xyzw))


def test_umeyama_recovers_known_sim3():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    R = geometry.quat_to_rotmat(geometry.so3_exp(np.array([0.3, -1.2, 2.0])))
    y = 2.5 * x @ R.T + [1, 2, 3]
    a = umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(a.rotation, R, atol=1e-12)
    np.testing.assert_allclose(a.translation, [1, 2, 3], atol=1e-12)
    assert a.scale == pytest.approx(2.5, rel=1e-12)
    assert np.linalg.det(umeyama(x, -y).rotation) == pytest.approx(1.0)  # never a reflection
    with pytest.raises(UserError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1, 0, 0]), np.outer(np.arange(5.0), [0, 1, 0]))


def test_alignment_modes_remove_what_they_should():
    ref = _traj()
    R = geometry.quat_to_rotmat(geometry.quat_from_euler(0.2, 0.1, -1.0))
    rigid = _transform(ref, R, np.array([3.0, -2.0, 1.0]), 1.0)
    scaled = _transform(ref, R, np.array([3.0, -2.0, 1.0]), 0.5)
    assert ape.ate_rmse(ref, align(rigid, ref, "se3")[0]) < 1e-9
    assert ape.are_rmse_deg(ref, align(rigid, ref, "se3")[0]) < 1e-6
    assert ape.ate_rmse(ref, align(scaled, ref, "se3")[0]) > 0.1
    assert ape.ate_rmse(ref, align(scaled, ref, "sim3")[0]) < 1e-9
    assert ape.ate_rmse(ref, align(rigid, ref, "none")[0]) > 1.0
    with pytest.raises(UserError, match="alignment"):
        align(rigid, ref, "affine")


def test_ate_and_are_known_values():
    ref = _traj(n=100)
    off = Trajectory(ref.timestamps, ref.positions + [0.3, 0.4, 0.0],
                     geometry.quat_mul(ref.quats_xyzw, geometry.so3_exp(np.array([0, 0, np.deg2rad(5.0)]))[None]))
    assert ape.ate_rmse(ref, off) == pytest.approx(0.5, rel=1e-12)
    np.testing.assert_allclose(ape.are_errors_deg(ref, off), 5.0, rtol=1e-9)
    # -q is the same rotation: ARE must not see the sign.
    flipped = Trajectory(ref.timestamps, ref.positions, -ref.quats_xyzw)
    assert ape.are_rmse_deg(ref, flipped) < 1e-6


def test_rpe_pairs_and_known_drift():
    assert [tuple(a) for a in zip(*rpe.pair_indices(10, 3))] == [(0, 3), (3, 6), (6, 9)]
    assert len(rpe.pair_indices(10, 3, all_pairs=True)[0]) == 7
    n = 101
    t = np.arange(n, dtype=float)
    ref = Trajectory(t, np.stack([t, 0 * t, 0 * t], 1), np.tile([0, 0, 0, 1.0], (n, 1)))
    est = Trajectory(t, np.stack([1.1 * t, 0 * t, 0 * t], 1), np.tile([0, 0, 0, 1.0], (n, 1)))
    te, re = rpe.rpe_errors(ref, est, delta=10)
    np.testing.assert_allclose(te, 1.0, rtol=1e-12)   # 10 m step, 10 % too long
    np.testing.assert_allclose(re, 0.0, atol=1e-9)


def test_matching_indices_like_evo_bruteforce():
    rng = np.random.default_rng(1)
    s2 = np.sort(rng.uniform(0, 10, 300))
    s1 = np.sort(rng.uniform(-0.5, 10.5, 200))
    i1, i2 = matching_indices(s1, s2, max_diff=0.02)
    # brute force with evo's rules: nearest; ties to the earlier stamp; within max_diff
    want = [(i, int(np.argmin(np.abs(s2 - s)))) for i, s in enumerate(s1) if np.min(np.abs(s2 - s)) <= 0.02]
    assert list(zip(i1.tolist(), i2.tolist())) == want
    # unsorted second list takes the linear path and must agree
    perm = rng.permutation(len(s2))
    j1, j2 = matching_indices(s1, s2[perm], max_diff=0.02)
    assert np.array_equal(j1, i1) and np.array_equal(perm[j2], i2)


def test_associate_offset_and_no_match():
    ref = _traj(n=50)
    est = Trajectory(ref.timestamps + 5.0, ref.positions, ref.quats_xyzw)
    with pytest.raises(UserError, match="no matching timestamps"):
        associate(ref, est)
    r, e = associate(ref, est, offset=-5.0)
    assert len(r) == len(e) == len(ref)


def test_kitti_known_scale_and_yaw_drift():
    # Straight 1200 m path, 1 m per frame: the segment from f of length L ends at f+L+1.
    n = 1201
    t = np.arange(n, dtype=float)
    q0 = np.tile([0, 0, 0, 1.0], (n, 1))
    gt = Trajectory(t, np.stack([t, 0 * t, 0 * t], 1), q0)
    est = Trajectory(t, gt.positions * 1.02, q0)
    seg = kitti_segment_errors(gt, est)
    L = seg[:, 0]
    np.testing.assert_allclose(seg[:, 1], 0.02 * (L + 1) / L, rtol=1e-9)
    # first frames 0,10,... ; length L fits while f + L + 1 <= 1200
    assert len(seg) == sum(len(range(0, 1200 - L, 10)) for L in range(100, 900, 100))
    k = np.deg2rad(0.001)  # yaw error growing 0.001 deg per metre
    est_r = Trajectory(t, gt.positions, geometry.quat_from_euler(0 * t, 0 * t, k * t))
    m = kitti_metrics(gt, est_r)
    expect = np.mean(np.rad2deg(k * (L + 1) / L)) * 100
    assert m["r_rel_deg_per_100m"] == pytest.approx(expect, rel=1e-6)
    assert kitti_metrics(gt.subset(slice(0, 50)), est.subset(slice(0, 50)))["t_rel_pct"] is None


def test_attitude_metrics_known_values_and_wrap():
    ref = np.array([[0.0, 0.0], [10.0, -5.0], [179.0, 0.0]])
    est = np.array([[1.0, 0.0], [8.0, -5.0], [-179.0, 3.0]])
    m = attitude_metrics(ref, est)
    e = np.array([1.0, -2.0, 2.0])  # 179 -> -179 is +2 deg, not -358
    assert m["roll"]["mae_deg"] == pytest.approx(np.mean(np.abs(e)))
    assert m["roll"]["rmse_deg"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert m["roll"]["std_deg"] == pytest.approx(np.std(e))
    assert m["pitch"]["mae_deg"] == pytest.approx(1.0)
    q = geometry.quat_from_euler(np.deg2rad([10.0]), np.deg2rad([-20.0]), np.deg2rad([130.0]))
    np.testing.assert_allclose(roll_pitch_from_quats(q), [[10.0, -20.0]], atol=1e-9)


def test_evaluate_trajectories_report_is_json_clean():
    ref = _traj(n=120)
    rep = evaluate_trajectories(ref, ref, delta=500)  # more frames than poses: no RPE pairs
    assert rep["ate_rmse_m"] < 1e-9 and rep["matched_poses"] == len(ref)
    assert rep["rpe_pairs"] == 0 and rep["rpe_trans_rmse_m"] is None
    assert rep["kitti_t_rel_pct"] is None


hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is a dev dependency")
from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(rv=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
       t=st.lists(st.floats(-100, 100), min_size=3, max_size=3),
       s=st.floats(0.2, 5.0), seed=st.integers(0, 2**16))
def test_aligned_errors_invariant_to_a_global_similarity(rv, t, s, seed):
    # Moving the estimate by any similarity must not change sim3-aligned ATE nor any RPE
    # rotation error; se3 alignment never does worse than none.
    rng = np.random.default_rng(seed)
    ref = _traj(seed % 5, n=60)
    noisy = Trajectory(ref.timestamps, ref.positions + rng.normal(0, 0.05, ref.positions.shape),
                       geometry.quat_mul(ref.quats_xyzw, geometry.so3_exp(rng.normal(0, 0.02, (len(ref), 3)))))
    R = geometry.quat_to_rotmat(geometry.so3_exp(np.array(rv)))
    moved = _transform(noisy, R, np.array(t), s)
    base = evaluate_trajectories(ref, noisy, align="sim3", delta=3)
    got = evaluate_trajectories(ref, moved, align="sim3", delta=3)
    assert got["ate_rmse_m"] == pytest.approx(base["ate_rmse_m"], rel=1e-6, abs=1e-9)
    assert got["rpe_rot_rmse_deg"] == pytest.approx(base["rpe_rot_rmse_deg"], rel=1e-6, abs=1e-6)
    r_se3 = evaluate_trajectories(ref, moved, align="se3")["ate_rmse_m"]
    r_none = evaluate_trajectories(ref, moved, align="none")["ate_rmse_m"]
    assert r_se3 <= r_none + 1e-9
