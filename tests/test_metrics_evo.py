"""ATE/ARE/RPE and association agree with the evo package on the same TUM files (1e-6 rel)."""

import numpy as np
import pytest

from edgevio.data import geometry, loaders, synthetic
from edgevio.data.trajectory import Trajectory
from edgevio.metrics import ape, rpe
from edgevio.metrics.align import align
from edgevio.metrics.associate import associate
from edgevio.metrics.evaluate import evaluate_files

try:
    from evo.core import metrics as evo_metrics
    from evo.core import sync as evo_sync
    from evo.tools import file_interface as evo_files
    EVO_MISSING = None
except Exception as exc:  # noqa: BLE001 - any import failure means "no evo here"
    EVO_MISSING = f"evo not importable ({exc.__class__.__name__}: {exc}); pip install evo (dev extra)"

pytestmark = pytest.mark.skipif(EVO_MISSING is not None, reason=EVO_MISSING or "")


@pytest.fixture(scope="module", params=["figure_eight", "random"])
def files(request, tmp_path_factory):
    d = tmp_path_factory.mktemp(request.param)
    _, m = synthetic.generate_motion(request.param, 15.0, 200.0, seed=11)
    ref = m.trajectory.subset(slice(None, None, 4))       # 50 Hz reference
    rng = np.random.default_rng(3)
    est_idx = np.arange(0, len(m.trajectory), 5)           # 40 Hz estimate, jittered stamps
    src = m.trajectory.subset(est_idx)
    R = geometry.quat_to_rotmat(geometry.quat_from_euler(0.1, -0.2, 0.7))
    est = Trajectory(src.timestamps + rng.uniform(-0.003, 0.003, len(src)),
                     1.3 * src.positions @ R.T + [0.5, -1.0, 0.2] + np.cumsum(rng.normal(0, 0.01, (len(src), 3)), 0),
                     geometry.quat_mul(geometry.rotmat_to_quat(R)[None],
                                       geometry.quat_mul(src.quats_xyzw, geometry.so3_exp(rng.normal(0, 0.03, (len(src), 3))))))
    loaders.write_tum_trajectory(d / "ref.txt", ref)
    loaders.write_tum_trajectory(d / "est.txt", est)
    return d / "ref.txt", d / "est.txt"


def _evo_pair(ref_path, est_path, mode):
    r = evo_files.read_tum_trajectory_file(str(ref_path))
    e = evo_files.read_tum_trajectory_file(str(est_path))
    r, e = evo_sync.associate_trajectories(r, e, max_diff=0.01)
    if mode != "none":
        e.align(r, correct_scale=(mode == "sim3"))
    return r, e


def _evo_stat(metric, pair):
    metric.process_data(pair)
    return metric.get_statistic(evo_metrics.StatisticsType.rmse)


@pytest.mark.parametrize("mode", ["se3", "sim3", "none"])
def test_ape_matches_evo(files, mode):
    ref_path, est_path = files
    r, e = associate(loaders.read_tum_trajectory(ref_path), loaders.read_tum_trajectory(est_path))
    e_al, _ = align(e, r, mode)
    er, ee = _evo_pair(ref_path, est_path, mode)
    assert len(r) == er.num_poses and len(r) > 100
    np.testing.assert_allclose(r.timestamps, er.timestamps, rtol=0, atol=0)
    np.testing.assert_allclose(e.timestamps, ee.timestamps, rtol=0, atol=0)
    ate = _evo_stat(evo_metrics.APE(evo_metrics.PoseRelation.translation_part), (er, ee))
    are = _evo_stat(evo_metrics.APE(evo_metrics.PoseRelation.rotation_angle_deg), (er, ee))
    np.testing.assert_allclose(ape.ate_rmse(r, e_al), ate, rtol=1e-6)
    np.testing.assert_allclose(ape.are_rmse_deg(r, e_al), are, rtol=1e-6)


@pytest.mark.parametrize("delta", [1, 7])
@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_rpe_matches_evo(files, delta, mode):
    ref_path, est_path = files
    rep = evaluate_files(ref_path, est_path, align=mode, delta=delta)
    er, ee = _evo_pair(ref_path, est_path, mode)
    kw = dict(delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
    rt = _evo_stat(evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, **kw), (er, ee))
    rr = _evo_stat(evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_deg, **kw), (er, ee))
    np.testing.assert_allclose(rep["rpe_trans_rmse_m"], rt, rtol=1e-6)
    np.testing.assert_allclose(rep["rpe_rot_rmse_deg"], rr, rtol=1e-6)


def test_rpe_all_pairs_matches_evo(files):
    ref_path, est_path = files
    r, e = associate(loaders.read_tum_trajectory(ref_path), loaders.read_tum_trajectory(est_path))
    e_al, _ = align(e, r, "se3")
    t_err, _ = rpe.rpe_errors(r, e_al, delta=3, all_pairs=True)
    er, ee = _evo_pair(ref_path, est_path, "se3")
    m = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=3,
                        delta_unit=evo_metrics.Unit.frames, all_pairs=True)
    m.process_data((er, ee))
    np.testing.assert_allclose(t_err, m.error, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("delta_m", [0.5, 2.0])
def test_rpe_in_metres_matches_evo(files, delta_m):
    ref_path, est_path = files
    rep = evaluate_files(ref_path, est_path, align="se3", delta=delta_m, delta_unit="m")
    er, ee = _evo_pair(ref_path, est_path, "se3")
    kw = dict(delta=delta_m, delta_unit=evo_metrics.Unit.meters, all_pairs=False)
    m = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, **kw)
    m.process_data((er, ee))
    assert rep["rpe_pairs"] == len(m.error) > 3
    np.testing.assert_allclose(rep["rpe_trans_rmse_m"], m.get_statistic(evo_metrics.StatisticsType.rmse), rtol=1e-6)
    rr = _evo_stat(evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_deg, **kw), (er, ee))
    np.testing.assert_allclose(rep["rpe_rot_rmse_deg"], rr, rtol=1e-6)
