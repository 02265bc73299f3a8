"""Readers and writers for real dataset formats (REFERENCE.md section 6), numpy in, numpy out.

- TUM trajectory: `t x y z qx qy qz qw` (xyzw), '#' comments; what evo reads and writes.
- EuRoC MAV: mav0/imu0/data.csv (`t[ns], w_xyz, a_xyz`) and
  mav0/state_groundtruth_estimate0/data.csv (`t[ns], p_xyz, q_wxyz (w first!), v, bg, ba`).
- KITTI odometry poses: 12 numbers per line, row-major 3x4 [R|t]; no timestamps (frame index).
- TUM-VIE: `<seq>-events_left.h5` (/events/x, /events/y, /events/t [us], /events/p, /ms_to_idx),
  imu_data.txt (`t[us] gx gy gz ax ay az temp`), mocap_data.txt (`t[us] px py pz qx qy qz qw`).

Every reader returns xyzw quaternions and seconds, and turns a missing or malformed file into
UserError naming the file and line. h5py is imported only by the TUM-VIE event reader.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgevio import fileio
from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory
from edgevio.errors import UserError


def _read_table(path: str | Path, ncols: int | tuple[int, ...], what: str, delimiter: str | None = None) -> np.ndarray:
    """Numeric rows of a text table; '#' lines and blank lines are skipped."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} file {path} does not exist.")
    allowed = (ncols,) if isinstance(ncols, int) else ncols
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{what} file {path} cannot be read as text ({exc.__class__.__name__}).") from None
    fast = _fast_table(text, allowed)
    if fast is not None:
        return fast
    rows = []
    width = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("%"):
            continue
        parts = s.split(delimiter) if delimiter else s.replace(",", " ").split()
        parts = [p.strip() for p in parts]
        if len(parts) not in allowed or (width is not None and len(parts) != width):
            want = " or ".join(map(str, allowed))
            raise UserError(f"{what} file {path} line {lineno} has {len(parts)} columns, expected {want}.")
        width = len(parts)
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise UserError(f"{what} file {path} line {lineno} has a non-numeric value.") from None
        if not all(np.isfinite(vals)):
            raise UserError(f"{what} file {path} line {lineno} has a NaN or infinite value.")
        rows.append(vals)
    if not rows:
        raise UserError(f"{what} file {path} has no data rows.")
    return np.asarray(rows, dtype=np.float64)


def _fast_table(text: str, allowed: tuple[int, ...]) -> np.ndarray | None:
    """np.loadtxt for well-formed files; None sends the caller to the line-by-line parser,
    which exists to name the offending line."""
    import io
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            a = np.loadtxt(io.StringIO(text.replace(",", " ")), comments=("#", "%"), ndmin=2)
    except (ValueError, UserWarning):
        return None
    if a.size == 0 or a.shape[1] not in allowed or not np.all(np.isfinite(a)):
        return None
    return a


def _check_increasing(t: np.ndarray, path, what: str) -> None:
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if len(bad):
        raise UserError(f"{what} file {path}: timestamps are not strictly increasing at data row {bad[0] + 2}.")


def _check_quats(q: np.ndarray, path, what: str) -> None:
    norms = np.linalg.norm(q, axis=1)
    bad = np.nonzero(np.abs(norms - 1.0) > 1e-2)[0]
    if len(bad):
        raise UserError(f"{what} file {path}: quaternion on data row {bad[0] + 1} has norm {norms[bad[0]]:.4g}, not 1.")


# ------------------------------------------------------------------------------- TUM

def read_tum_trajectory(path: str | Path) -> Trajectory:
    a = _read_table(path, 8, "TUM trajectory")
    _check_increasing(a[:, 0], path, "TUM trajectory")
    _check_quats(a[:, 4:8], path, "TUM trajectory")
    return Trajectory(a[:, 0], a[:, 1:4], a[:, 4:8])


def format_tum_trajectory(traj: Trajectory) -> str:
    # repr-exact floats so a write/read round trip is lossless.
    lines = [" ".join(repr(float(v)) for v in (t, *p, *q))
             for t, p, q in zip(traj.timestamps, traj.positions, traj.quats_xyzw)]
    return "\n".join(lines) + "\n"


def write_tum_trajectory(path: str | Path, traj: Trajectory) -> None:
    """`t x y z qx qy qz qw` per line (xyzw, as evo expects), written atomically."""
    fileio.write_text(path, format_tum_trajectory(traj))


# ------------------------------------------------------------------------------- KITTI

def read_kitti_poses(path: str | Path, rate_hz: float = 1.0) -> Trajectory:
    """KITTI poses; timestamps are frame_index / rate_hz (the format has none)."""
    a = _read_table(path, 12, "KITTI poses")
    T = np.zeros((len(a), 4, 4))
    T[:, :3, :] = a.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    R = T[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.nonzero(err > 1e-3)[0]
    if len(bad):
        raise UserError(f"KITTI poses file {path}: pose on data row {bad[0] + 1} is not a rotation matrix.")
    return Trajectory.from_matrices(np.arange(len(a)) / rate_hz, T)


def write_kitti_poses(path: str | Path, traj: Trajectory) -> None:
    M = traj.matrices()[:, :3, :].reshape(len(traj), 12)
    fileio.write_text(path, "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in M))


# ------------------------------------------------------------------------------- EuRoC

@dataclass(frozen=True)
class ImuTable:
    timestamps: np.ndarray   # (N,) s
    gyro: np.ndarray         # (N,3) rad/s
    accel: np.ndarray        # (N,3) m/s^2


def _euroc_file(root: str | Path, sub: str) -> Path:
    root = Path(root)
    # Accept the sequence folder, its mav0, or the csv itself.
    for cand in (root, root / "data.csv", root / sub / "data.csv", root / "mav0" / sub / "data.csv"):
        if cand.is_file():
            return cand
    raise UserError(f"EuRoC file {root / 'mav0' / sub / 'data.csv'} does not exist.")


def read_euroc_imu(root: str | Path) -> ImuTable:
    path = _euroc_file(root, "imu0")
    a = _read_table(path, 7, "EuRoC IMU")
    _check_increasing(a[:, 0], path, "EuRoC IMU")
    return ImuTable(a[:, 0] * 1e-9, a[:, 1:4], a[:, 4:7])


def read_euroc_groundtruth(root: str | Path) -> Trajectory:
    """state_groundtruth_estimate0: quaternion columns are w,x,y,z; returned as xyzw."""
    path = _euroc_file(root, "state_groundtruth_estimate0")
    a = _read_table(path, (8, 17), "EuRoC ground truth")
    _check_increasing(a[:, 0], path, "EuRoC ground truth")
    _check_quats(a[:, 4:8], path, "EuRoC ground truth")
    return Trajectory(a[:, 0] * 1e-9, a[:, 1:4], geometry.wxyz_to_xyzw(a[:, 4:8]))


def write_euroc_imu(path: str | Path, imu: ImuTable) -> None:
    head = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
    ns = np.round(imu.timestamps * 1e9).astype(np.int64)
    body = "".join(f"{n}," + ",".join(repr(float(v)) for v in (*g, *a)) + "\n"
                   for n, g, a in zip(ns, imu.gyro, imu.accel))
    fileio.write_text(path, head + body)


def write_euroc_groundtruth(path: str | Path, traj: Trajectory, velocity: np.ndarray | None = None) -> None:
    """17 columns: t[ns], p, q (w first), v, gyro bias, accel bias (biases written as 0)."""
    head = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
            "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
            "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
            "b_a_RS_S_z [m s^-2]\n")
    v = np.zeros((len(traj), 3)) if velocity is None else np.asarray(velocity)
    ns = np.round(traj.timestamps * 1e9).astype(np.int64)
    rows = np.concatenate([traj.positions, traj.quats_wxyz, v, np.zeros((len(traj), 6))], 1)
    fileio.write_text(path, head + "".join(f"{n}," + ",".join(repr(float(x)) for x in r) + "\n"
                                           for n, r in zip(ns, rows)))


# ------------------------------------------------------------------------------- TUM-VIE

@dataclass(frozen=True)
class Events:
    x: np.ndarray       # uint16 pixels
    y: np.ndarray       # uint16
    t_us: np.ndarray    # int64 microseconds
    p: np.ndarray       # int8, polarity as stored (TUM-VIE: 0/1)


def read_tumvie_events(path: str | Path, t_start_us: int | None = None, t_end_us: int | None = None) -> Events:
    """Events of a TUM-VIE h5 file, optionally only [t_start_us, t_end_us) using /ms_to_idx
    (ms_to_idx[k] = index of the first event with t >= k ms) so a slice reads only its part.

    The real files are compressed with HDF5 filter plugins: if the optional package
    `hdf5plugin` is installed it is imported here, which registers them with h5py."""
    import h5py

    try:  # optional: only needed for the compressed files TUM-VIE distributes
        import hdf5plugin  # noqa: F401
    except ImportError:
        pass

    path = Path(path)
    if not path.is_file():
        raise UserError(f"TUM-VIE events file {path} does not exist.")
    try:
        with h5py.File(path, "r") as f:
            for key in ("events/x", "events/y", "events/t", "events/p"):
                if key not in f:
                    raise UserError(f"TUM-VIE events file {path} lacks the dataset /{key}.")
            n = f["events/t"].shape[0]
            lo, hi = 0, n
            if (t_start_us is not None or t_end_us is not None) and "ms_to_idx" in f:
                m2i = f["ms_to_idx"]
                if t_start_us is not None:
                    lo = int(m2i[min(max(int(t_start_us // 1000), 0), len(m2i) - 1)])
                if t_end_us is not None:
                    k = int(-(-t_end_us // 1000))
                    hi = int(m2i[k]) if k < len(m2i) else n
            ev = {k: f[f"events/{k}"][lo:hi] for k in "xytp"}
    except UserError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise UserError(f"TUM-VIE events file {path} is not a readable HDF5 event file ({exc}).") from None
    lens = {len(v) for v in ev.values()}
    if len(lens) != 1:
        raise UserError(f"TUM-VIE events file {path} has /events datasets of different lengths.")
    t = ev["t"].astype(np.int64)
    keep = np.ones(len(t), bool)
    if t_start_us is not None:
        keep &= t >= t_start_us
    if t_end_us is not None:
        keep &= t < t_end_us
    return Events(ev["x"][keep].astype(np.uint16), ev["y"][keep].astype(np.uint16), t[keep],
                  ev["p"][keep].astype(np.int8))


def write_tumvie_events(path: str | Path, events: Events, compression: str | None = None) -> None:
    """TUM-VIE layout (x, y uint16; t int64 us; p uint8 0/1; ms_to_idx uint64), atomically."""
    import h5py

    t = np.asarray(events.t_us, dtype=np.int64)
    p01 = (np.asarray(events.p) > 0).astype(np.uint8)  # TUM-VIE stores 0/1 polarity
    n_ms = int(t[-1] // 1000) + 2 if len(t) else 1
    ms_to_idx = np.searchsorted(t, np.arange(n_ms) * 1000, side="left").astype(np.uint64)
    with fileio.atomic_open(path, "wb") as fh:
        with h5py.File(fh, "w") as f:
            g = f.create_group("events")
            g.create_dataset("x", data=np.asarray(events.x, np.uint16), compression=compression)
            g.create_dataset("y", data=np.asarray(events.y, np.uint16), compression=compression)
            g.create_dataset("t", data=t, compression=compression)
            g.create_dataset("p", data=p01, compression=compression)
            f.create_dataset("ms_to_idx", data=ms_to_idx)


def read_tumvie_imu(path: str | Path) -> ImuTable:
    """imu_data.txt: t[us] gx gy gz ax ay az temp (temperature dropped)."""
    a = _read_table(path, (7, 8), "TUM-VIE IMU")
    _check_increasing(a[:, 0], path, "TUM-VIE IMU")
    return ImuTable(a[:, 0] * 1e-6, a[:, 1:4], a[:, 4:7])


def read_tumvie_mocap(path: str | Path) -> Trajectory:
    """mocap_data.txt: t[us] px py pz qx qy qz qw (xyzw)."""
    a = _read_table(path, 8, "TUM-VIE mocap")
    _check_increasing(a[:, 0], path, "TUM-VIE mocap")
    _check_quats(a[:, 4:8], path, "TUM-VIE mocap")
    return Trajectory(a[:, 0] * 1e-6, a[:, 1:4], a[:, 4:8])


def write_tumvie_imu(path: str | Path, imu: ImuTable, temperature_c: float = 25.0) -> None:
    us = np.round(imu.timestamps * 1e6).astype(np.int64)
    fileio.write_text(path, "".join(f"{u} " + " ".join(repr(float(v)) for v in (*g, *a)) + f" {temperature_c}\n"
                                    for u, g, a in zip(us, imu.gyro, imu.accel)))


def write_tumvie_mocap(path: str | Path, traj: Trajectory) -> None:
    us = np.round(traj.timestamps * 1e6).astype(np.int64)
    fileio.write_text(path, "".join(f"{u} " + " ".join(repr(float(v)) for v in (*p, *q)) + "\n"
                                    for u, p, q in zip(us, traj.positions, traj.quats_xyzw)))


# ------------------------------------------------------------------------------- dispatch

TRAJECTORY_FORMATS = ("tum", "euroc", "kitti")


def read_trajectory(path: str | Path, fmt: str = "tum") -> Trajectory:
    """A trajectory file in one of TRAJECTORY_FORMATS (euroc: the ground-truth csv layout)."""
    if fmt == "tum":
        return read_tum_trajectory(path)
    if fmt == "euroc":
        return read_euroc_groundtruth(path)
    if fmt == "kitti":
        return read_kitti_poses(path)
    raise UserError(f"trajectory format {fmt!r} is not one of {', '.join(TRAJECTORY_FORMATS)}.")
