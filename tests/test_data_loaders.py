"""Loaders on small files written in the exact dataset formats, and their error sentences."""

import numpy as np
import pytest

from edgevio.data import geometry, loaders, synthetic
from edgevio.errors import UserError


@pytest.fixture(scope="module")
def motion():
    _, m = synthetic.generate_motion("ellipse", 2.0, 200.0, seed=0)
    return m


def test_tum_roundtrip_exact(tmp_path, motion):
    tr = motion.trajectory
    loaders.write_tum_trajectory(tmp_path / "t.txt", tr)
    first = (tmp_path / "t.txt").read_text().splitlines()[0].split()
    assert len(first) == 8 and float(first[7]) == tr.quats_xyzw[0, 3]  # qw is last
    back = loaders.read_tum_trajectory(tmp_path / "t.txt")
    np.testing.assert_array_equal(back.timestamps, tr.timestamps)
    np.testing.assert_array_equal(back.positions, tr.positions)
    np.testing.assert_allclose(back.quats_xyzw, tr.quats_xyzw, atol=1e-15)


def test_euroc_hand_written_files(tmp_path):
    # Exactly the EuRoC layout: header line, ns stamps, comma separated, quaternion w first.
    imu = tmp_path / "mav0" / "imu0"
    gt = tmp_path / "mav0" / "state_groundtruth_estimate0"
    imu.mkdir(parents=True)
    gt.mkdir(parents=True)
    (imu / "data.csv").write_text(
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
        "1403636579758555392,-0.099134701513277898,0.14032447186034408,0.02094395102393195,"
        "8.1476917083333333,-0.37592158333333331,-2.4026292499999999\n"
        "1403636579763555584,-0.099134701513277898,0.13613568165555769,0.01954768762233649,"
        "8.033280791666666,-0.40861041666666664,-2.4026292499999999\n")
    (gt / "data.csv").write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
        "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n"
        "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,"
        "-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n"
        "1403636580843555328,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,-0.082863,"
        "-0.029272,0.033992,0.804771,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593\n")
    t = loaders.read_euroc_imu(tmp_path)
    assert t.timestamps[1] - t.timestamps[0] == pytest.approx(0.005, abs=1e-6)
    assert t.gyro[0, 0] == pytest.approx(-0.0991347015) and t.accel[0, 0] == pytest.approx(8.14769170)
    g = loaders.read_euroc_groundtruth(tmp_path / "mav0")
    np.testing.assert_allclose(g.quats_xyzw[0], geometry.quat_normalize([-0.153029, -0.827383, -0.082152, 0.534108]))
    assert g.positions[1, 2] == pytest.approx(0.787350)


def test_euroc_writer_roundtrip(tmp_path, motion):
    tr = motion.trajectory
    imu = loaders.ImuTable(tr.timestamps + 1403636579.0, motion.gyro, motion.specific_force)
    loaders.write_euroc_imu(tmp_path / "imu.csv", imu)
    loaders.write_euroc_groundtruth(tmp_path / "gt.csv", tr, motion.velocity)
    assert len((tmp_path / "gt.csv").read_text().splitlines()[1].split(",")) == 17
    back = loaders.read_euroc_imu(tmp_path / "imu.csv")
    np.testing.assert_allclose(back.timestamps, imu.timestamps, atol=1e-6)
    np.testing.assert_array_equal(back.gyro, imu.gyro)
    g = loaders.read_euroc_groundtruth(tmp_path / "gt.csv")
    np.testing.assert_allclose(g.quats_xyzw, tr.quats_xyzw, atol=1e-15)


def test_kitti_roundtrip(tmp_path, motion):
    tr = motion.trajectory.subset(slice(0, 50))
    loaders.write_kitti_poses(tmp_path / "00.txt", tr)
    assert len((tmp_path / "00.txt").read_text().splitlines()[0].split()) == 12
    back = loaders.read_kitti_poses(tmp_path / "00.txt")
    np.testing.assert_allclose(back.matrices(), tr.matrices(), atol=1e-12)
    np.testing.assert_array_equal(back.timestamps, np.arange(50))
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 2 0 0 0 0 1 0\n")
    with pytest.raises(UserError, match="not a rotation matrix"):
        loaders.read_kitti_poses(tmp_path / "bad.txt")


def test_tumvie_roundtrip(tmp_path, motion):
    pytest.importorskip("h5py", reason="h5py is a runtime dependency; pip install h5py")
    seq = synthetic.generate_sequence("circle", seed=0, duration_s=0.2)
    _, ev = synthetic.simulate_events(seq.model, seq.motion.trajectory.timestamps, seq.camera,
                                      seq.texture, np.random.default_rng(0), full_stream=True)
    ev = loaders.Events(ev.x, ev.y, ev.t_us, ev.p)
    path = tmp_path / "seq-events_left.h5"
    loaders.write_tumvie_events(path, ev, compression="gzip")
    import h5py
    with h5py.File(path, "r") as f:  # the TUM-VIE layout itself
        assert f["events/x"].dtype == np.uint16 and f["events/t"].dtype == np.int64
        assert set(np.unique(f["events/p"][:])) <= {0, 1}
        m2i = f["ms_to_idx"][:]
        t = f["events/t"][:]
        assert np.all(t[m2i[1:-1]] >= np.arange(1, len(m2i) - 1) * 1000)
    back = loaders.read_tumvie_events(path)
    np.testing.assert_array_equal(back.t_us, ev.t_us)
    np.testing.assert_array_equal(back.x, ev.x)
    np.testing.assert_array_equal(back.p, (ev.p > 0).astype(np.int8))
    part = loaders.read_tumvie_events(path, 50_000, 120_000)
    want = (ev.t_us >= 50_000) & (ev.t_us < 120_000)
    np.testing.assert_array_equal(part.t_us, ev.t_us[want])

    tr = motion.trajectory
    loaders.write_tumvie_imu(tmp_path / "imu_data.txt", loaders.ImuTable(tr.timestamps, motion.gyro, motion.specific_force))
    assert len((tmp_path / "imu_data.txt").read_text().splitlines()[0].split()) == 8  # + temperature
    imu = loaders.read_tumvie_imu(tmp_path / "imu_data.txt")
    np.testing.assert_allclose(imu.timestamps, tr.timestamps, atol=1e-6)
    np.testing.assert_array_equal(imu.accel, motion.specific_force)
    loaders.write_tumvie_mocap(tmp_path / "mocap_data.txt", tr)
    mc = loaders.read_tumvie_mocap(tmp_path / "mocap_data.txt")
    np.testing.assert_allclose(mc.quats_xyzw, tr.quats_xyzw, atol=1e-15)


def test_tumvie_bad_h5(tmp_path):
    pytest.importorskip("h5py", reason="h5py is a runtime dependency; pip install h5py")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(UserError, match="junk.h5"):
        loaders.read_tumvie_events(tmp_path / "junk.h5")
    import h5py
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f.create_dataset("events/x", data=np.zeros(3, np.uint16))
    with pytest.raises(UserError, match="lacks the dataset /events/y"):
        loaders.read_tumvie_events(tmp_path / "empty.h5")


@pytest.mark.parametrize("text, match", [
    ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n", "line 2 has 7 columns"),
    ("# header\n0 0 0 0 0 0 0 1\n1 0 0 zero 0 0 0 1\n", "line 3 has a non-numeric value"),
    ("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", "not strictly increasing"),
    ("0 0 0 0 0 0 0 2\n", "norm 2"),
    ("# only a comment\n", "no data rows"),
    ("0 nan 0 0 0 0 0 1\n", "line 1 has a NaN"),
])
def test_bad_tum_files_name_file_and_line(tmp_path, text, match):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(UserError, match=match) as exc:
        loaders.read_tum_trajectory(p)
    assert str(p) in str(exc.value)


def test_missing_and_binary_files(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        loaders.read_tum_trajectory(tmp_path / "nope.txt")
    with pytest.raises(UserError, match="does not exist"):
        loaders.read_euroc_imu(tmp_path)
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(UserError, match="bin.txt"):
        loaders.read_tum_trajectory(tmp_path / "bin.txt")
