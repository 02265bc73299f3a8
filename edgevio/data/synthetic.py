"""Seeded synthetic sequences: trajectories, IMU, events, frames and horizon image pairs.

Everything here is a pure function of its arguments and a numpy Generator, so the same
seed gives identical arrays. Conventions (fixed, relied on by windows.py and the tests):

- World frame: z up, gravity g_world = (0, 0, -9.81) m/s^2. A textured plane lies at z = 0.
- Body (IMU) frame: x forward, y left, z up (FLU). Orientation quaternions are **xyzw**,
  body -> world (v_world = R(q) v_body), as TUM files store them.
- IMU: gyro = body angular velocity (rad/s); accel = specific force in the body frame,
  f = R^T (a_world - g_world), so a level IMU at rest reads (0, 0, +9.81). Default 200 Hz.
- Event camera: pinhole, rigidly mounted looking straight down (camera z = -body z,
  camera x = body x, camera y = -body y). Events fire when a pixel's log brightness moves
  by `threshold` from its last event level (ESIM-style linear interpolation of timestamps).
- Euler angles (roll, pitch, yaw) are ZYX: R = Rz(yaw) Ry(pitch) Rx(roll); with FLU axes a
  positive pitch puts the nose down and a positive roll puts the right side down.

Derivatives come from central differences of the analytic trajectory functions
(step 1e-4 s), which is accurate to ~1e-7 and keeps each shape a one-line formula.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from edgevio.data import geometry
from edgevio.data.trajectory import Trajectory

GRAVITY = 9.81
G_WORLD = np.array([0.0, 0.0, -GRAVITY])
SHAPES = ("circle", "figure_eight", "ellipse", "spiral", "cycloid", "sine", "random")
# Body -> camera rotation of the down-facing camera (180 deg about body x).
R_BODY_CAM = np.diag([1.0, -1.0, -1.0])
_H = 1e-4  # finite-difference step (s)


# --------------------------------------------------------------------------- trajectories

@dataclass(frozen=True)
class TrajectoryModel:
    """A smooth 6-DoF trajectory as functions of time; `shape` names its family."""

    shape: str
    position: Callable[[np.ndarray], np.ndarray]          # t (N,) -> (N,3)
    euler: Callable[[np.ndarray], np.ndarray]             # t (N,) -> (N,3) roll,pitch,yaw
    params: dict = field(default_factory=dict)

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N,3) and xyzw quaternions (N,4), hemisphere-continuous in t."""
        t = np.asarray(t, dtype=np.float64)
        e = self.euler(t)
        q = geometry.quat_from_euler(e[:, 0], e[:, 1], e[:, 2])
        return self.position(t), geometry.quat_continuous(q)


@dataclass(frozen=True)
class Motion:
    """Ground truth sampled at `trajectory.timestamps`, with the kinematics an IMU sees."""

    shape: str
    trajectory: Trajectory
    velocity: np.ndarray        # (N,3) world m/s
    accel_world: np.ndarray     # (N,3) world m/s^2, kinematic (no gravity)
    gyro: np.ndarray            # (N,3) body rad/s (true angular velocity)
    specific_force: np.ndarray  # (N,3) body m/s^2, R^T (a - g)


def _heading_yaw(position: Callable) -> Callable:
    def yaw(t):
        v = (position(t + 1e-5) - position(t - 1e-5)) / 2e-5
        return np.arctan2(v[:, 1], v[:, 0])
    return yaw


def _sines(rng: np.random.Generator, n: int, amp: tuple, freq_hz: tuple):
    """Sum of n random sinusoids: a smooth, bounded, band-limited signal."""
    a = rng.uniform(*amp, size=n) * rng.choice([-1, 1], size=n)
    f = rng.uniform(*freq_hz, size=n)
    ph = rng.uniform(0, 2 * np.pi, size=n)
    return lambda t: np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)


def make_trajectory_model(shape: str, rng: np.random.Generator) -> TrajectoryModel:
    """Random parameters for one of SHAPES (seed 002's families plus random smooth 6-DoF)."""
    if shape not in SHAPES:
        raise ValueError(f"unknown trajectory shape {shape!r}; choose one of {', '.join(SHAPES)}")
    h = rng.uniform(1.5, 3.0)                               # altitude above the plane
    dz = _sines(rng, 2, (0.05, 0.2), (0.05, 0.3))            # small heave
    speed = rng.uniform(0.6, 1.8)                            # m/s, quadrotor-like
    r = rng.uniform(1.5, 4.0)
    b = r * rng.uniform(0.4, 0.8)
    w = speed / r                                            # rad/s of the parameter
    ph = rng.uniform(0, 2 * np.pi)
    c = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0])

    def z(t):
        return h + dz(t)

    if shape == "circle":
        pos = lambda t: np.stack([r * np.cos(w * t + ph), r * np.sin(w * t + ph), z(t)], 1) + c
    elif shape == "ellipse":
        pos = lambda t: np.stack([r * np.cos(w * t + ph), b * np.sin(w * t + ph), z(t)], 1) + c
    elif shape == "figure_eight":  # lemniscate of Gerono: velocity never vanishes
        pos = lambda t: np.stack([r * np.sin(w * t + ph), b * np.sin(2 * (w * t + ph)) / 2, z(t)], 1) + c
    elif shape == "spiral":  # radius breathes in and out while the height climbs and falls
        wr = rng.uniform(0.1, 0.3)
        rad = lambda t: r * (0.6 + 0.4 * np.cos(wr * t))
        pos = lambda t: np.stack([rad(t) * np.cos(w * t + ph), rad(t) * np.sin(w * t + ph),
                                  z(t) + 0.5 * np.sin(0.5 * wr * t)], 1) + c
    elif shape == "cycloid":  # curtate trochoid (d < rc): no cusps, so heading is defined
        rc = rng.uniform(0.5, 1.2)
        d = rc * rng.uniform(0.3, 0.7)
        wc = speed / rc
        pos = lambda t: np.stack([rc * wc * t - d * np.sin(wc * t + ph), rc - d * np.cos(wc * t + ph), z(t)], 1) + c
    elif shape == "sine":
        amp = rng.uniform(0.5, 2.0)
        ws = rng.uniform(0.3, 1.0)
        pos = lambda t: np.stack([speed * t, amp * np.sin(ws * t + ph), z(t)], 1) + c
    else:  # random smooth 6-DoF
        sx, sy = _sines(rng, 3, (0.5, 2.0), (0.03, 0.2)), _sines(rng, 3, (0.5, 2.0), (0.03, 0.2))
        pos = lambda t: np.stack([sx(t), sy(t), z(t)], 1) + c

    roll = _sines(rng, 2, (0.02, 0.15), (0.1, 0.6))
    pitch = _sines(rng, 2, (0.02, 0.15), (0.1, 0.6))
    if shape == "random":
        yaw_off = rng.uniform(-np.pi, np.pi)
        ys = _sines(rng, 3, (0.3, 1.5), (0.02, 0.2))
        yaw = lambda t: yaw_off + ys(t)
    else:
        yaw = _heading_yaw(pos)  # face along the direction of travel
    eul = lambda t: np.stack([roll(t), pitch(t), yaw(t)], 1)
    return TrajectoryModel(shape, pos, eul, {"altitude": h, "speed": speed})


def sample_motion(model: TrajectoryModel, t: np.ndarray) -> Motion:
    """Evaluate pose and IMU kinematics at times t (s)."""
    t = np.asarray(t, dtype=np.float64)
    p, q = model.pose(t)
    pp, pm = model.position(t + _H), model.position(t - _H)
    v = (pp - pm) / (2 * _H)
    a = (pp - 2 * p + pm) / (_H * _H)
    _, qp = model.pose(t + _H)
    _, qm = model.pose(t - _H)
    # Body-frame rate: log(q(t-h)^-1 q(t+h)) / 2h is sign-invariant and second-order accurate.
    gyro = geometry.so3_log(geometry.quat_mul(geometry.quat_conj(qm), qp)) / (2 * _H)
    f = geometry.quat_rotate(geometry.quat_conj(q), a - G_WORLD)
    return Motion(model.shape, Trajectory(t, p, q), v, a, gyro, f)


def generate_motion(shape: str, duration_s: float = 20.0, rate_hz: float = 200.0,
                    rng: np.random.Generator | None = None, seed: int = 0) -> tuple[TrajectoryModel, Motion]:
    """A random trajectory of `shape` sampled at rate_hz for duration_s (t starts at 0)."""
    rng = rng if rng is not None else np.random.default_rng(seed)
    model = make_trajectory_model(shape, rng)
    n = int(round(duration_s * rate_hz)) + 1
    return model, sample_motion(model, np.arange(n) / rate_hz)


# --------------------------------------------------------------------------------- IMU

@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise model (Kalibr convention). Defaults: Bosch BMI160 class (seed 000)."""

    gyro_noise_density: float = 1.2e-4    # rad/s/sqrt(Hz)  (0.007 deg/s/sqrt(Hz))
    accel_noise_density: float = 1.8e-3   # m/s^2/sqrt(Hz)  (180 ug/sqrt(Hz))
    gyro_bias_walk: float = 2.0e-5        # rad/s^2/sqrt(Hz)
    accel_bias_walk: float = 3.0e-3       # m/s^3/sqrt(Hz)
    gyro_bias_init: float = 2e-3          # rad/s, std of the initial bias
    accel_bias_init: float = 2e-2         # m/s^2


@dataclass(frozen=True)
class ImuData:
    timestamps: np.ndarray   # (N,) s
    gyro: np.ndarray         # (N,3) rad/s, body
    accel: np.ndarray        # (N,3) m/s^2, body specific force
    gyro_bias: np.ndarray    # (N,3) true bias added to gyro
    accel_bias: np.ndarray   # (N,3)


def simulate_imu(motion: Motion, noise: ImuNoise | None = ImuNoise(),
                 rng: np.random.Generator | None = None) -> ImuData:
    """IMU readings at the motion's timestamps: truth + bias random walk + white noise.

    noise=None gives the noiseless, bias-free readings (used to check consistency)."""
    t = motion.trajectory.timestamps
    n = len(t)
    if noise is None:
        z = np.zeros((n, 3))
        return ImuData(t, motion.gyro.copy(), motion.specific_force.copy(), z, z.copy())
    rng = rng if rng is not None else np.random.default_rng(0)
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0
    # Discrete white noise std = density / sqrt(dt); bias walk step std = walk * sqrt(dt).
    bg = rng.normal(0, noise.gyro_bias_init, 3) + np.cumsum(
        rng.normal(0, noise.gyro_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
    ba = rng.normal(0, noise.accel_bias_init, 3) + np.cumsum(
        rng.normal(0, noise.accel_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
    gyro = motion.gyro + bg + rng.normal(0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    accel = motion.specific_force + ba + rng.normal(0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    return ImuData(t, gyro, accel, bg, ba)


# ------------------------------------------------------------------- plane and camera

@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics; pixel (u, v) = (x right, y down) in the image."""

    width: int = 64
    height: int = 48
    hfov_deg: float = 90.0

    @property
    def f(self) -> float:
        return (self.width / 2) / np.tan(np.deg2rad(self.hfov_deg) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.f, 0, self.width / 2], [0, self.f, self.height / 2], [0, 0, 1.0]])

    def rays(self) -> np.ndarray:
        """(H*W, 3) camera-frame ray directions through pixel centres, row-major."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        x = (u.ravel() + 0.5 - self.width / 2) / self.f
        y = (v.ravel() + 0.5 - self.height / 2) / self.f
        return np.stack([x, y, np.ones_like(x)], 1)


@dataclass(frozen=True)
class PlaneTexture:
    """A periodic random texture on the z=0 plane (tile of extent_m metres), log-brightness."""

    log_image: np.ndarray   # (S, S) log intensity
    extent_m: float

    @staticmethod
    def random(rng: np.random.Generator, size: int = 256, extent_m: float = 8.0,
               feature_m: float = 0.15) -> "PlaneTexture":
        # Filtered white noise in the Fourier domain: periodic (tiles seamlessly) and
        # band-limited to features of ~feature_m, so a 64-px camera does not alias badly.
        noise = rng.normal(size=(size, size))
        fx = np.fft.fftfreq(size, d=extent_m / size)
        k = np.sqrt(fx[:, None] ** 2 + fx[None, :] ** 2)
        filt = np.exp(-0.5 * (k * feature_m * 2) ** 2) / np.maximum(k, 1.0 / extent_m) ** 0.5
        img = np.real(np.fft.ifft2(np.fft.fft2(noise) * filt))
        img = (img - img.min()) / (img.max() - img.min())
        return PlaneTexture(np.log(0.05 + 0.95 * img).astype(np.float32), extent_m)

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear, wrap-around lookup of log brightness at world (x, y) metres."""
        s = self.log_image.shape[0]
        gx = x * (s / self.extent_m)
        gy = y * (s / self.extent_m)
        fx0 = np.floor(gx)
        fy0 = np.floor(gy)
        fx, fy = gx - fx0, gy - fy0
        x0 = np.mod(fx0.astype(np.int32), s)
        y0 = np.mod(fy0.astype(np.int32), s)
        # Padded copy (one extra row/column) makes the +1 neighbours plain offsets.
        pad = self._padded()
        i00 = y0 * (s + 1) + x0
        flat = pad.ravel()
        a, b = flat.take(i00), flat.take(i00 + 1)
        c, d = flat.take(i00 + s + 1), flat.take(i00 + s + 2)
        return a + fx * (b - a) + fy * ((c + fx * (d - c)) - (a + fx * (b - a)))

    def _padded(self) -> np.ndarray:
        cached = self.__dict__.get("_pad")
        if cached is None:
            im = self.log_image
            cached = np.pad(im, ((0, 1), (0, 1)), mode="wrap")
            object.__setattr__(self, "_pad", cached)
        return cached


def render_log_intensity(p: np.ndarray, q: np.ndarray, camera: Camera, texture: PlaneTexture,
                         chunk: int = 64) -> np.ndarray:
    """Log brightness (F, H*W) seen by the down-facing camera at body poses (p, q xyzw)."""
    # float32 halves memory traffic; texture positions stay well within float32 precision.
    rays_c = camera.rays().astype(np.float32)
    out = np.empty((len(p), len(rays_c)), np.float32)
    R_wc = (geometry.quat_to_rotmat(q) @ R_BODY_CAM).astype(np.float32)
    p = np.asarray(p, dtype=np.float32)
    # Ray-plane intersection as one projective map per frame: with d = R_wc r,
    # X = p_x - p_z d_x / d_z = ((p_x R_2 - p_z R_0) . r) / (R_2 . r), same for Y.
    px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
    M = np.stack([px * R_wc[:, 2] - pz * R_wc[:, 0], py * R_wc[:, 2] - pz * R_wc[:, 1], R_wc[:, 2]], 1)
    for s in range(0, len(p), chunk):
        h = np.matmul(rays_c[None], np.swapaxes(M[s:s + chunk], 1, 2))  # (f, P, 3)
        dz = h[..., 2]
        # Rays that do not hit the plane (horizon in view) see a flat dim background.
        hit = dz < -1e-3
        inv = 1.0 / np.minimum(dz, np.float32(-1e-3))
        val = texture.sample(h[..., 0] * inv, h[..., 1] * inv)
        if not hit.all():
            val = np.where(hit, val, np.float32(np.log(0.05)))
        out[s:s + chunk] = val
    return out


def render_frames(model: TrajectoryModel, t: np.ndarray, camera: Camera, texture: PlaneTexture) -> np.ndarray:
    """Grayscale uint8 frames (F, H, W) of the plane at times t."""
    p, q = model.pose(np.asarray(t, dtype=np.float64))
    img = np.exp(render_log_intensity(p, q, camera, texture))
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8).reshape(len(t), camera.height, camera.width)


# ------------------------------------------------------------------------------ events

@dataclass(frozen=True)
class EventSlots:
    """At most one event per slot (t_{k-1}, t_k] of the frame/IMU clock (seed 000's reduction).

    x, y in pixels, t in microseconds from the sequence start, p in {-1, +1}; slots with no
    event have valid=False and x=y=t=p=0. Slot 0 (before the first sample) is always empty.
    """

    x: np.ndarray
    y: np.ndarray
    t_us: np.ndarray
    p: np.ndarray
    valid: np.ndarray
    count: np.ndarray        # events the full stream had in each slot


@dataclass(frozen=True)
class EventStream:
    x: np.ndarray            # uint16
    y: np.ndarray            # uint16
    t_us: np.ndarray         # int64, microseconds
    p: np.ndarray            # int8, {-1, +1}


def simulate_events(model: TrajectoryModel, t: np.ndarray, camera: Camera, texture: PlaneTexture,
                    rng: np.random.Generator, threshold: float = 0.2,
                    full_stream: bool = False) -> tuple[EventSlots, EventStream | None]:
    """Events of the plane between consecutive times t (the IMU clock, typically 5 ms apart).

    Each pixel keeps its last event level; when log brightness moves n*threshold away, it
    fires n events with linearly interpolated timestamps. Per slot one event is drawn
    uniformly from all events in it, which is exactly seed 000's random down-sampling,
    without materialising the full stream (set full_stream=True to get it too)."""
    t = np.asarray(t, dtype=np.float64)
    p, q = model.pose(t)
    L = render_log_intensity(p, q, camera, texture)
    n_slots, n_px = L.shape
    ref = L[0].copy()
    sx, sy, st, sp = (np.zeros(n_slots, np.int64), np.zeros(n_slots, np.int64),
                      np.zeros(n_slots, np.int64), np.zeros(n_slots, np.int64))
    valid = np.zeros(n_slots, bool)
    count = np.zeros(n_slots, np.int64)
    stream = []
    for k in range(1, n_slots):
        prev, cur = L[k - 1], L[k]
        diff = cur - ref
        n = np.floor(np.abs(diff) / threshold).astype(np.int64)
        total = int(n.sum())
        count[k] = total
        if total:
            sign = np.sign(diff).astype(np.float32)
            t0, dt = t[k - 1], t[k] - t[k - 1]
            # Uniform over events: pick a firing pixel with weight n, then one of its crossings.
            j = int(rng.integers(total))
            cs = np.cumsum(n)
            px = int(np.searchsorted(cs, j, side="right"))
            m = j - (int(cs[px - 1]) if px else 0) + 1
            level = ref[px] + sign[px] * m * threshold
            dl = cur[px] - prev[px]
            frac = min(max((level - prev[px]) / dl, 0.0), 1.0) if dl != 0 else 1.0
            sx[k], sy[k] = px % camera.width, px // camera.width
            st[k] = int(round((t0 + frac * dt) * 1e6))
            sp[k] = int(sign[px])
            valid[k] = True
            if full_stream:
                idx = np.repeat(np.nonzero(n)[0], n[n > 0])
                mm = np.arange(total) - np.repeat(np.cumsum(n[n > 0]) - n[n > 0], n[n > 0]) + 1
                lv = ref[idx] + sign[idx] * mm * threshold
                dli = cur[idx] - prev[idx]
                fr = np.clip((lv - prev[idx]) / np.where(dli != 0, dli, 1.0), 0.0, 1.0)
                te = np.round((t0 + fr * dt) * 1e6).astype(np.int64)
                order = np.argsort(te, kind="stable")
                stream.append((idx[order], te[order], sign[idx][order]))
            ref = ref + sign * (n * np.float32(threshold))
    slots = EventSlots(sx, sy, st, sp, valid, count)
    if not full_stream:
        return slots, None
    if stream:
        idx = np.concatenate([s[0] for s in stream])
        te = np.concatenate([s[1] for s in stream])
        pol = np.concatenate([s[2] for s in stream])
    else:
        idx = te = pol = np.zeros(0, np.int64)
    ev = EventStream((idx % camera.width).astype(np.uint16), (idx // camera.width).astype(np.uint16),
                     te.astype(np.int64), pol.astype(np.int8))
    return slots, ev


# ------------------------------------------------------------------- full sequences

@dataclass(frozen=True)
class SyntheticSequence:
    model: TrajectoryModel
    motion: Motion
    imu: ImuData
    events: EventSlots
    camera: Camera
    texture: PlaneTexture


def generate_sequence(shape: str, seed: int, duration_s: float = 20.0, imu_rate_hz: float = 200.0,
                      noise: ImuNoise | None = ImuNoise(), camera: Camera = Camera(),
                      event_threshold: float = 0.2) -> SyntheticSequence:
    """One sequence: trajectory, IMU at imu_rate_hz and one event per IMU slot."""
    rng = np.random.default_rng([seed, SHAPES.index(shape) if shape in SHAPES else 99])
    model, motion = generate_motion(shape, duration_s, imu_rate_hz, rng=rng)
    imu = simulate_imu(motion, noise, rng)
    texture = PlaneTexture.random(rng)
    slots, _ = simulate_events(model, motion.trajectory.timestamps, camera, texture, rng, event_threshold)
    return SyntheticSequence(model, motion, imu, slots, camera, texture)


# ------------------------------------------------------------------- horizon pairs (seed 003)

def render_horizon_pairs(roll_rad: np.ndarray, pitch_rad: np.ndarray, rng: np.random.Generator,
                         size: int = 64, hfov_deg: float = 75.0, camera_yaws_deg=(0.0, 90.0),
                         noise_std: float = 0.03) -> np.ndarray:
    """Grayscale float32 images (N, 2, size, size) in [0,1] of a sea horizon seen by two
    forward cameras mounted camera_yaws_deg apart (DC-DOES's perpendicular pair).

    Rig attitude: R = Rz(yaw) Ry(pitch) Rx(roll) with random yaw (the sea is yaw-invariant
    except for its wave texture). Sky brightens with elevation; sea has a wave texture."""
    roll_rad = np.asarray(roll_rad, dtype=np.float64)
    pitch_rad = np.asarray(pitch_rad, dtype=np.float64)
    n = len(roll_rad)
    f = (size / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    v, u = np.mgrid[0:size, 0:size]
    # Camera looks along body x; image right = -y (FLU), image down = -z.
    d_cam = np.stack([np.ones(size * size), -(u.ravel() + 0.5 - size / 2) / f,
                      -(v.ravel() + 0.5 - size / 2) / f], 1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    yaw = rng.uniform(-np.pi, np.pi, n)
    q_rig = geometry.quat_from_euler(roll_rad, pitch_rad, yaw)
    wave_k = rng.uniform(20, 60, (n, 1))
    wave_ph = rng.uniform(0, 2 * np.pi, (n, 1))
    sky_level = rng.uniform(0.65, 0.9, (n, 1))
    sea_level = rng.uniform(0.2, 0.45, (n, 1))
    out = np.empty((n, len(camera_yaws_deg), size, size), np.float32)
    for ci, cy in enumerate(camera_yaws_deg):
        q_cam = geometry.quat_mul(q_rig, geometry.quat_from_euler(0.0, 0.0, np.deg2rad(cy))[None])
        d = np.einsum("nij,pj->npi", geometry.quat_to_rotmat(q_cam), d_cam)
        elev = d[..., 2]
        az = np.arctan2(d[..., 1], d[..., 0])
        sky = sky_level + 0.25 * elev
        # Waves: brightness ripples that compress towards the horizon (perspective).
        sea = sea_level + 0.05 * np.sin(wave_k * az + wave_ph + 3.0 / np.maximum(-elev, 0.02))
        img = np.where(elev > 0, sky, sea) + rng.normal(0, noise_std, elev.shape)
        out[:, ci] = np.clip(img, 0, 1).reshape(n, size, size)
    return out
