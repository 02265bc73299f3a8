"""Seed 000: attention-based event-camera VIO for the STM32N6 NPU (Barone et al.).

Input window (B, T=50, C=17): 4 event features (x, y, t, p), 6 IMU (gx, gy, gz, ax, ay, az,
the order of edgevio.data.windows), 7 previous pose (px, py, pz, qx, qy, qz, qw), all
standard-scaled. Output: 7 values, absolute
position in metres and a quaternion in xyzw order, normalized with eps = 1e-7 (eq. 1).

Architecture (section III, Table V best config): 1x1-conv embedding 17 -> 32, learned
positional encoding, stacked encoder blocks with convolutional self-attention (CSA, dw
kernel 5), BatchNorm, ff_dim 136, global max pooling, 7-layer MLP head
128-96-128-256-128-32-96, then 7 outputs. Table V does not mark num_blocks, ff_dim or the
positional-encoding choice; one block, ff_dim 136 and a learned encoding reproduce the
paper's figures: 119,809 float weights including BatchNorm statistics = 468.0 KiB
(paper: ~468 KiB) and ~120.5 KiB as int8 weights + int32 biases (paper: 120.61 KiB).

residual_pose (not in the paper; the MCU variant uses "body"): the network outputs a
correction of the previous pose read back from its own input by constant convs, instead of
the absolute pose: "world" adds it to [p, q]; "body" adds it to p and composes q_prev with a
body-frame increment. forward_raw (training, float rollouts) returns the absolute pose; the
deployed graph (forward_increment, what `edgevio export` traces) outputs the increment only,
and the host composes it with the previous pose in float (compose, postprocess.compose_pose_np;
ONNX metadata edgevio.output_kind = pose_increment, edgevio.compose): an int8 absolute pose
has an LSB of ~0.15 m and ~1 degree, more than one 50 ms step, and each update rounded away.

gyro_prior, tilt_gain, rot_correction (not in the paper; the MCU variant's rotation, "body"
mode only, the other modes ignore them). The body-frame increment starts from the physics instead of from the identity:

  gyro_prior: between consecutive windows (`stride` samples at `rate_hz`: the data
    contract's 10 at 200 Hz) the attitude turns by the gyro integral over the last `stride`
    intervals of the window; its first-order quaternion is [0.5 * dt * sum w, 1], the sum
    by the trapezoid rule over the last stride + 1 rows (as the dead-reckoning baseline
    integrates). A constant 1x1 Conv picks the gyro channels and undoes the input scaler
    (weights = scaler scale, bias = scaler mean, derived by set_input_scaler as for the
    previous-pose picks), then a constant depthwise Conv of kernel length T holds 0.5 * dt
    * the trapezoid taps (0 on the earlier rows): 4 * (C + T) constants, where one dense
    (4, C, T) conv would store 4 * C * T, nearly all zero.
  tilt_gain: a complementary-filter term, 0.5 * gain * (f / g) x (R(q_prev)^T e_z) with f
    the window's mean specific force: roll and pitch are observable through gravity, yaw
    is not (the term has no component about the up axis). Constant pick conv + average
    pooling for f, Gemm/Mul-only bilinear forms (blocks.BilinearForm) for the up axis and
    the cross product. The MCU variant's gain 0.003 was chosen on training sequences
    (physics alone, no network, 7 training sequences of seed 0: ARE 1.59 deg at gain 0,
    1.46 at 0.002, 1.45 at 0.003, 1.50 at 0.005).
  rot_correction: the learned, zero-initialized correction added to the increment comes
    from the head ("head") or from a small branch of its own ("imu": constant pick of the
    IMU and event channels, 1x1 conv + ReLU, max pooling, Linear) that never sees the
    previous-pose channels. Training perturbs exactly those channels (exposure-bias
    noise of 2 deg against clean targets); a head correction learns to undo that noise
    and, in the noise-free rollout, drifts (held-out ARE, seed 0: "head" 1.88 / 1.67 deg
    without / with the tilt term, "imu" 1.35 / 1.17; dead reckoning 1.34), while the "imu"
    branch only learns what the IMU and events predict.

The pose is q_prev + q_prev * d with d the increment minus the identity: the same value as
q_prev * (identity + d), but the small d is the graph's output (with p's increment dp), its
int8 scale sized by one step's motion, apart from the unit w.
"""

from __future__ import annotations

import torch
from torch import nn

from edgevio.zoo.blocks import (BODY_UP_TERMS, CROSS_TERMS, BilinearForm, ConvSelfAttention, EncoderBlock,
                                QuaternionProduct, SoftmaxSelfAttention)
from edgevio.zoo.postprocess import QUAT_EPS, compose_metadata, compose_pose, normalize_pose

PAPER_MLP = (128, 96, 128, 256, 128, 32, 96)
GYRO_CHANNELS = slice(4, 7)  # gx, gy, gz in the window's channel order (edgevio.data.windows)
ACCEL_CHANNELS = slice(7, 10)


class Seed000VIO(nn.Module):
    """CSA (or softmax) transformer VIO regressor; see the module docstring."""

    input_names = ("window",)
    output_names = ("pose",)

    def __init__(self, seq_len: int = 50, in_channels: int = 17, embedding_dim: int = 32,
                 num_blocks: int = 1, ff_dim: int = 136, dw_kernel_size: int = 5,
                 mlp_dims: tuple[int, ...] = PAPER_MLP, pooling: str = "max",
                 positional_encoding: bool = True, dropout: float = 0.2,
                 mlp_dropout: float = 0.3, use_batch_norm: bool = True,
                 attention: str = "csa", num_heads: int = 2, eps: float = QUAT_EPS,
                 residual_pose: bool | str = False, gyro_prior: bool = False,
                 stride: int = 10, rate_hz: float = 200.0, rot_correction: str = "head",
                 rot_correction_dim: int = 16, tilt_gain: float = 0.0, gravity: float = 9.81):
        super().__init__()
        if attention not in ("csa", "softmax"):
            raise ValueError(f"attention must be 'csa' or 'softmax', got {attention!r}")
        if pooling not in ("max", "avg", "none"):
            raise ValueError(f"pooling must be max, avg or none, got {pooling!r}")
        self.seq_len, self.in_channels, self.eps = seq_len, in_channels, eps
        dim = embedding_dim or in_channels  # Table V: embedding_dim 0 = no embedding
        self.embed = nn.Conv1d(in_channels, dim, 1) if embedding_dim else nn.Identity()
        # Learned encoding; a factory call rather than nn.init keeps meta-device builds instant.
        self.pos = nn.Parameter(0.02 * torch.randn(1, dim, seq_len)) if positional_encoding else None

        def make_attention() -> nn.Module:
            if attention == "csa":
                return ConvSelfAttention(dim, seq_len, dw_kernel_size)
            return SoftmaxSelfAttention(dim, num_heads)

        self.blocks = nn.Sequential(*[EncoderBlock(dim, ff_dim, make_attention(), dropout, use_batch_norm)
                                      for _ in range(num_blocks)])
        # Pooling as a MaxPool/AveragePool over the whole window: a native NPU op,
        # where ReduceMax is only conditionally mapped.
        if pooling == "max":
            self.pool = nn.Sequential(nn.MaxPool1d(seq_len), nn.Flatten())
            width = dim
        elif pooling == "avg":
            self.pool = nn.Sequential(nn.AvgPool1d(seq_len), nn.Flatten())
            width = dim
        else:
            self.pool = nn.Flatten()
            width = dim * seq_len
        layers: list[nn.Module] = []
        for h in mlp_dims:
            layers += [nn.Linear(width, h), nn.ReLU(), nn.Dropout(mlp_dropout)]
            width = h
        mode = {False: "none", True: "world"}.get(residual_pose, residual_pose)
        if mode not in ("none", "world", "body"):
            raise ValueError(f"residual_pose must be none, world or body, got {residual_pose!r}")
        self.residual_pose = mode
        # The rotation-increment options shape the "body" increment; the other modes have
        # none, so they ignore them (one override, residual_pose=world, switches the MCU entry).
        body = mode == "body"
        if not 1 <= stride < seq_len or rate_hz <= 0:
            raise ValueError(f"need 1 <= stride < seq_len and rate_hz > 0, got stride {stride}, rate_hz {rate_hz}")
        if rot_correction not in ("head", "imu"):
            raise ValueError(f"rot_correction must be head or imu, got {rot_correction!r}")
        if body and tilt_gain and not gyro_prior:
            raise ValueError("tilt_gain needs gyro_prior")
        self.gyro_prior, self.stride, self.rate_hz = bool(gyro_prior) and body, int(stride), float(rate_hz)
        self.rot_correction = rot_correction if body else "head"
        self.tilt_gain, self.gravity = (float(tilt_gain) if body else 0.0), float(gravity)
        self.head = nn.Sequential(*layers)
        if mode == "body":
            # Position: world-frame correction; orientation: q = q_prev * r with r a
            # body-frame increment, which is (nearly) linear in the gyro samples, where an
            # additive world-frame correction is bilinear in q_prev and the gyro.
            self.pos_out = nn.Linear(width, 3)
            if self.rot_correction == "imu":
                # A branch of its own that sees the IMU and event channels only: the
                # previous-pose channels are what training perturbs (exposure-bias noise),
                # and a correction that sees them learns to undo a noise that the rollout
                # does not have. Constant 1x1 pick conv of the first C - 7 channels, a 1x1
                # conv + ReLU, max pooling over the window.
                n_imu = in_channels - 7
                pick = torch.zeros(n_imu, in_channels, 1)
                pick[torch.arange(n_imu), torch.arange(n_imu), 0] = 1.0
                self.register_buffer("imu_pick_weight", pick)
                self.rot_branch = nn.Sequential(nn.Conv1d(n_imu, rot_correction_dim, 1), nn.ReLU(),
                                                nn.MaxPool1d(seq_len), nn.Flatten())
                self.rot_out = nn.Linear(rot_correction_dim, 4)
            else:
                self.rot_out = nn.Linear(width, 4)
            nn.init.zeros_(self.rot_out.weight)
            nn.init.zeros_(self.rot_out.bias)
            self.register_buffer("identity_quat", torch.tensor([0.0, 0.0, 0.0, 1.0]))
            self.quat_product = QuaternionProduct()
            if self.gyro_prior:
                # Channels x, y, z of the increment's vector part; channel w stays 0 (the
                # unit w is the q_prev term of the output sum).
                self.register_buffer("gyro_pick_weight", torch.zeros(4, in_channels, 1))
                self.register_buffer("gyro_pick_bias", torch.zeros(4))
                self.register_buffer("gyro_taps", torch.zeros(4, 1, seq_len))
                self.gyro_taps[:3, 0] = (0.5 / self.rate_hz) * self._trapezoid_taps()
                self._set_gyro_pick([0.0] * 3, [1.0] * 3)
            if self.tilt_gain:
                self.register_buffer("accel_pick_weight", torch.zeros(3, in_channels, 1))
                self.register_buffer("accel_pick_bias", torch.zeros(3))
                self._set_accel_pick([0.0] * 3, [1.0] * 3)
                self.body_up = BilinearForm(4, 4, 3, BODY_UP_TERMS)
                # 0.5 * gain folded into the combining weights; row w of the increment is 0.
                self.tilt_cross = BilinearForm(3, 3, 4, [(k, i, j, 0.5 * self.tilt_gain * c)
                                                         for k, i, j, c in CROSS_TERMS])
        else:
            self.head.append(nn.Linear(width, 7))
        if mode != "none":
            # Constant 1x1 convs that pick the previous-pose channels (the last 7) out of the
            # scaled window and undo the input scaler: NPU-legal, unlike a Slice/Gather.
            # Separate position and quaternion picks avoid slicing their output as well.
            for part, lo, hi in (("pos", 0, 3), ("quat", 3, 7)):
                w = torch.zeros(hi - lo, in_channels, 1)
                w[torch.arange(hi - lo), in_channels - 7 + lo + torch.arange(hi - lo), 0] = 1.0
                self.register_buffer(f"prev_{part}_weight", w)
                self.register_buffer(f"prev_{part}_bias", torch.zeros(hi - lo))

    def set_input_scaler(self, mean, scale) -> None:
        """Tell a residual-pose model how its pose channels were standardized."""
        if self.residual_pose == "none":
            return
        full_mean = torch.as_tensor(mean, dtype=torch.float64)
        full_scale = torch.as_tensor(scale, dtype=torch.float64)
        mean, scale = full_mean.to(torch.float32)[-7:], full_scale.to(torch.float32)[-7:]
        for part, lo, hi in (("pos", 0, 3), ("quat", 3, 7)):
            w = getattr(self, f"prev_{part}_weight")
            new = torch.zeros_like(w)
            new[torch.arange(hi - lo), self.in_channels - 7 + lo + torch.arange(hi - lo), 0] = scale[lo:hi]
            w.copy_(new)
            getattr(self, f"prev_{part}_bias").copy_(mean[lo:hi])
        if self.gyro_prior:
            self._set_gyro_pick(full_mean[GYRO_CHANNELS], full_scale[GYRO_CHANNELS])
        if self.tilt_gain:
            self._set_accel_pick(full_mean[ACCEL_CHANNELS], full_scale[ACCEL_CHANNELS])

    def _set_accel_pick(self, mean, scale) -> None:
        # Specific force in units of g: (scaled * scale + mean) / gravity.
        w = torch.zeros(3, self.in_channels, 1)
        b = torch.zeros(3)
        for axis, ch in enumerate(range(ACCEL_CHANNELS.start, ACCEL_CHANNELS.stop)):
            w[axis, ch, 0] = float(scale[axis]) / self.gravity
            b[axis] = float(mean[axis]) / self.gravity
        self.accel_pick_weight.copy_(w)
        self.accel_pick_bias.copy_(b)

    def _tilt_increment(self, xt: torch.Tensor, q_prev: torch.Tensor) -> torch.Tensor:
        """(B, 4) 0.5 * gain * (mean specific force / g) x (up axis in the body frame of q_prev), w = 0.

        The complementary-filter term: it turns the attitude so that its predicted up axis
        moves toward the measured specific force (roll and pitch are observable through
        gravity; yaw is not, and the cross product has no component about the up axis).
        """
        f = nn.functional.conv1d(xt, self.accel_pick_weight, self.accel_pick_bias)
        f = torch.flatten(nn.functional.avg_pool1d(f, self.seq_len), 1)
        return self.tilt_cross(f, self.body_up(q_prev, q_prev))

    def _trapezoid_taps(self) -> torch.Tensor:
        """(T,) weights of the last `stride` intervals: 1/2, 1, ..., 1, 1/2 on the last stride + 1 rows."""
        taps = torch.zeros(self.seq_len, dtype=torch.float64)
        taps[-self.stride - 1:] = 1.0
        taps[-self.stride - 1] = taps[-1] = 0.5
        return taps

    def _set_gyro_pick(self, mean, scale) -> None:
        # raw gyro = scaled * scale + mean. Python floats: also works on the meta device.
        w = torch.zeros(4, self.in_channels, 1)
        b = torch.zeros(4)
        for axis, ch in enumerate(range(GYRO_CHANNELS.start, GYRO_CHANNELS.stop)):
            w[axis, ch, 0] = float(scale[axis])
            b[axis] = float(mean[axis])
        self.gyro_pick_weight.copy_(w)
        self.gyro_pick_bias.copy_(b)

    def _gyro_increment(self, xt: torch.Tensor) -> torch.Tensor:
        """(B, C, T) scaled window -> (B, 4) [0.5 dt integral of the gyro over the stride, 0]."""
        gyro = nn.functional.conv1d(xt, self.gyro_pick_weight, self.gyro_pick_bias)   # rad/s
        return torch.flatten(nn.functional.conv1d(gyro, self.gyro_taps, groups=4), 1)

    def _previous(self, xt: torch.Tensor, part: str) -> torch.Tensor:
        # The previous pose is repeated on every row; averaging over T reads it back.
        y = nn.functional.conv1d(xt, getattr(self, f"prev_{part}_weight"), getattr(self, f"prev_{part}_bias"))
        return torch.flatten(nn.functional.avg_pool1d(y, self.seq_len), 1)

    @property
    def input_spec(self) -> list[tuple[str, tuple[int, ...]]]:
        return [("window", (1, self.seq_len, self.in_channels))]

    @property
    def output_kind(self) -> str:
        """What the deployed graph outputs: "pose_increment" for a residual model, else "pose"."""
        return "pose" if self.residual_pose == "none" else "pose_increment"

    @property
    def deploy_output_names(self) -> tuple[str, ...]:
        return ("pose_increment",) if self.output_kind == "pose_increment" else self.output_names

    def forward_increment(self, window: torch.Tensor) -> torch.Tensor:
        """(B, T, C) -> (B, 7) increment: the deployed graph of a residual model.

        "body": [dp (world frame, m), dq (xyzw)] with p = p_prev + dp, q = q_prev + q_prev * dq
        (dq is the body-frame increment minus the identity: small, so its own int8 scale is
        fine-grained). "world": [dp, dq] added to [p_prev, q_prev]. The composition is
        postprocess.compose_pose (torch) / compose_pose_np (host); forward_raw applies it to
        the previous pose read back from the window. A "none" model has no increment.
        """
        if self.residual_pose == "none":
            raise ValueError("residual_pose='none': the model outputs the absolute pose, not an increment")
        xt = window.transpose(1, 2)
        h = self._features(xt)
        if self.residual_pose == "world":
            return h
        if self.rot_correction == "imu":
            correction = self.rot_out(self.rot_branch(nn.functional.conv1d(xt, self.imu_pick_weight)))
        else:
            correction = self.rot_out(h)
        increment = correction
        if self.gyro_prior:
            increment = self._gyro_increment(xt) + correction
            if self.tilt_gain:
                increment = increment + self._tilt_increment(xt, self._previous(xt, "quat"))
        return torch.cat([self.pos_out(h), increment], dim=1)

    def previous_pose(self, window: torch.Tensor) -> torch.Tensor:
        """(B, T, C) scaled window -> (B, 7) previous pose in physical units, read back as the graph does."""
        xt = window.transpose(1, 2)
        return torch.cat([self._previous(xt, "pos"), self._previous(xt, "quat")], dim=1)

    def compose(self, prev_pose: torch.Tensor, increment: torch.Tensor) -> torch.Tensor:
        """(B, 7) previous absolute pose + (B, 7) forward_increment -> (B, 7) raw absolute pose."""
        return compose_pose(prev_pose, increment, self.residual_pose, self.quat_product
                            if self.residual_pose == "body" else None)

    def compose_metadata(self) -> dict:
        """What a consumer of the exported increment graph needs to compose the pose."""
        return compose_metadata(self.residual_pose)

    def _features(self, xt: torch.Tensor) -> torch.Tensor:
        x = self.embed(xt)
        if self.pos is not None:
            x = x + self.pos
        return self.head(self.pool(self.blocks(x)))

    def forward_raw(self, window: torch.Tensor) -> torch.Tensor:
        """(B, T, C) -> (B, 7) absolute pose with an unnormalized quaternion.

        A residual model composes forward_increment (the deployed graph) with the previous
        pose read back from the window; training and float rollouts use this.
        """
        if self.residual_pose == "none":
            return self._features(window.transpose(1, 2))
        return self.compose(self.previous_pose(window), self.forward_increment(window))

    def postprocess(self, raw: torch.Tensor) -> torch.Tensor:
        return normalize_pose(raw, self.eps)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self.postprocess(self.forward_raw(window))


# The MCU variant: same layer types and depth of attention, a narrower head (~21K
# parameters, ~22 KB int8) so it trains in minutes on two CPU cores. It predicts the pose
# as a correction of the previous pose (residual_pose): regressing absolute positions of a
# 30 m trajectory to centimetres through a ReLU MLP is what the paper's form asks of it.
# Its rotation increment starts from the physics (module docstring): the gyro integral over
# the data contract's window spacing, stride 10 samples at 200 Hz
# (edgevio.data.windows.seed000_dataset), plus a complementary-filter tilt term, and a
# learned correction from the IMU and event channels only.
MCU_KWARGS = dict(embedding_dim=32, ff_dim=64, mlp_dims=(64, 64, 32), dropout=0.1, mlp_dropout=0.1,
                  residual_pose="body", gyro_prior=True, stride=10, rate_hz=200.0, tilt_gain=0.003,
                  rot_correction="imu")
