"""`edgevio evaluate` exit codes, summary and JSON report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from edgevio.cli import cli
from edgevio.data import geometry, loaders, synthetic
from edgevio.data.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    _, m = synthetic.generate_motion("circle", 10.0, 100.0, seed=0)
    ref = m.trajectory
    rng = np.random.default_rng(0)
    est = Trajectory(ref.timestamps, ref.positions + rng.normal(0, 0.02, ref.positions.shape),
                     geometry.quat_mul(ref.quats_xyzw, geometry.so3_exp(rng.normal(0, 0.01, (len(ref), 3)))))
    loaders.write_tum_trajectory(d / "ref.txt", ref)
    loaders.write_tum_trajectory(d / "est.txt", est)
    return d


def run(*args):
    return CliRunner().invoke(cli, ["evaluate", *map(str, args)])


def test_ok_summary_and_json(pair):
    r = run("--ref", pair / "ref.txt", "--est", pair / "est.txt", "--delta", 5, "--json", pair / "r.json")
    assert r.exit_code == 0, r.output
    assert "ATE rmse" in r.output and "RPE (delta 5 frames" in r.output
    rep = json.loads((pair / "r.json").read_text())
    for key in ("ate_rmse_m", "are_rmse_deg", "rpe_trans_rmse_m", "rpe_rot_rmse_deg",
                "kitti_t_rel_pct", "kitti_r_rel_deg_per_100m"):
        assert key in rep
    # 2 cm per-axis noise -> ATE ~ 2*sqrt(3) cm (alignment absorbs a little)
    assert 0.025 < rep["ate_rmse_m"] < 0.04
    assert rep["matched_poses"] == 1001 and rep["kitti_t_rel_pct"] is None
    # Deterministic report: same inputs give byte-identical JSON, with no absolute path.
    run("--ref", pair / "ref.txt", "--est", pair / "est.txt", "--delta", 5, "--json", pair / "r2.json")
    assert (pair / "r.json").read_bytes() == (pair / "r2.json").read_bytes()
    assert str(pair) not in (pair / "r.json").read_text()


def test_kitti_format(tmp_path):
    # A 2 km square loop at 1 m/frame: KITTI segments exist, t_rel reflects a 1 % scale error.
    s = np.arange(2000.0)
    side = (s // 500).astype(int)
    u = s % 500
    xy = np.select([side == 0, side == 1, side == 2, side == 3],
                   [np.stack([u, 0 * u], 1).T, np.stack([500 + 0 * u, u], 1).T,
                    np.stack([500 - u, 500 + 0 * u], 1).T, np.stack([0 * u, 500 - u], 1).T]).T
    yaw = side * np.pi / 2
    q = geometry.quat_from_euler(0 * s, 0 * s, yaw)
    ref = Trajectory(s, np.c_[xy, 0 * s], q)
    est = Trajectory(s, np.c_[xy * 1.01, 0 * s], q)
    loaders.write_kitti_poses(tmp_path / "gt.txt", ref)
    loaders.write_kitti_poses(tmp_path / "est.txt", est)
    r = run("--ref", tmp_path / "gt.txt", "--est", tmp_path / "est.txt", "--format", "kitti",
            "--align", "none", "--json", tmp_path / "k.json")
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "k.json").read_text())
    assert rep["kitti_segments"] > 100
    # 1 % of each segment's chord: exactly 1 % on straight segments, less across corners.
    assert 0.7 < rep["kitti_t_rel_pct"] < 1.0 * 101 / 100
    assert rep["kitti_r_rel_deg_per_100m"] < 1e-4
    assert "KITTI t_rel" in r.output
    loaders.write_kitti_poses(tmp_path / "short.txt", est.subset(slice(0, 10)))
    r = run("--ref", tmp_path / "gt.txt", "--est", tmp_path / "short.txt", "--format", "kitti")
    assert r.exit_code == 2 and "frame by frame" in r.output


def test_euroc_reference_tum_estimate(tmp_path, pair):
    ref = loaders.read_tum_trajectory(pair / "ref.txt")
    loaders.write_euroc_groundtruth(tmp_path / "data.csv", Trajectory(ref.timestamps + 1000.0, ref.positions, ref.quats_xyzw))
    est = loaders.read_tum_trajectory(pair / "ref.txt")
    loaders.write_tum_trajectory(tmp_path / "est.txt", Trajectory(est.timestamps + 1000.0, est.positions, est.quats_xyzw))
    r = run("--ref", tmp_path / "data.csv", "--est", tmp_path / "est.txt", "--format", "euroc",
            "--est-format", "tum", "--json", tmp_path / "e.json")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "e.json").read_text())["ate_rmse_m"] < 1e-9


@pytest.mark.parametrize("make, needle", [
    (lambda d: None, "does not exist"),
    (lambda d: (d / "x.txt").write_text("0 1 2\n"), "line 1 has 3 columns"),
    (lambda d: (d / "x.txt").write_bytes(b"\x00\xff\xfe\xfa"), "x.txt"),
    (lambda d: (d / "x.txt").write_text("100 0 0 0 0 0 0 1\n101 0 0 0 0 0 0 1\n102 0 1 0 0 0 0 1\n"), "no matching timestamps"),
])
def test_bad_estimate_exits_2_with_one_sentence(pair, tmp_path, make, needle):
    make(tmp_path)
    r = run("--ref", pair / "ref.txt", "--est", tmp_path / "x.txt")
    assert r.exit_code == 2
    assert needle in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_bad_delta_and_alignment_choice(pair):
    for bad in (["--delta", 0], ["--delta", 2.5], ["--delta", -1, "--delta-unit", "m"]):
        r = run("--ref", pair / "ref.txt", "--est", pair / "est.txt", *bad)
        assert r.exit_code == 2 and "--delta" in r.output, bad
    r = run("--ref", pair / "ref.txt", "--est", pair / "est.txt", "--delta", 1.5, "--delta-unit", "m")
    assert r.exit_code == 0 and "RPE (delta 1.5 m" in r.output
    r = run("--ref", pair / "ref.txt", "--est", pair / "est.txt", "--align", "affine")
    assert r.exit_code == 2


def test_json_unwritable_dir_exits_2(pair):
    r = run("--ref", pair / "ref.txt", "--est", pair / "est.txt", "--json", pair / "no" / "r.json")
    assert r.exit_code == 2 and "does not exist" in r.output


def test_module_entry_point(pair):
    # The real process: exit code and stderr, as a user's shell sees them.
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "edgevio.cli", "evaluate", "--ref", str(pair / "ref.txt"),
                        "--est", str(pair / "missing.txt")], capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 2 and p.stderr.startswith("error: ") and "missing.txt" in p.stderr
