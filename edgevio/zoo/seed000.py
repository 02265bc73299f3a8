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
body-frame increment. Both keep the output absolute and the graph NPU-legal.
"""

from __future__ import annotations

import torch
from torch import nn

from edgevio.zoo.blocks import ConvSelfAttention, EncoderBlock, QuaternionProduct, SoftmaxSelfAttention
from edgevio.zoo.postprocess import QUAT_EPS, normalize_pose

PAPER_MLP = (128, 96, 128, 256, 128, 32, 96)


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
                 residual_pose: bool | str = False):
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
        self.head = nn.Sequential(*layers)
        if mode == "body":
            # Position: world-frame correction; orientation: q = q_prev * r with r a
            # body-frame increment, which is (nearly) linear in the gyro samples, where an
            # additive world-frame correction is bilinear in q_prev and the gyro.
            self.pos_out = nn.Linear(width, 3)
            self.rot_out = nn.Linear(width, 4)
            nn.init.zeros_(self.rot_out.weight)
            nn.init.zeros_(self.rot_out.bias)
            self.register_buffer("identity_quat", torch.tensor([0.0, 0.0, 0.0, 1.0]))
            self.quat_product = QuaternionProduct()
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
        mean = torch.as_tensor(mean, dtype=torch.float32)[-7:]
        scale = torch.as_tensor(scale, dtype=torch.float32)[-7:]
        for part, lo, hi in (("pos", 0, 3), ("quat", 3, 7)):
            w = getattr(self, f"prev_{part}_weight")
            new = torch.zeros_like(w)
            new[torch.arange(hi - lo), self.in_channels - 7 + lo + torch.arange(hi - lo), 0] = scale[lo:hi]
            w.copy_(new)
            getattr(self, f"prev_{part}_bias").copy_(mean[lo:hi])

    def _previous(self, xt: torch.Tensor, part: str) -> torch.Tensor:
        # The previous pose is repeated on every row; averaging over T reads it back.
        y = nn.functional.conv1d(xt, getattr(self, f"prev_{part}_weight"), getattr(self, f"prev_{part}_bias"))
        return torch.flatten(nn.functional.avg_pool1d(y, self.seq_len), 1)

    @property
    def input_spec(self) -> list[tuple[str, tuple[int, ...]]]:
        return [("window", (1, self.seq_len, self.in_channels))]

    def forward_raw(self, window: torch.Tensor) -> torch.Tensor:
        """(B, T, C) -> (B, 7) with an unnormalized quaternion: the deployed graph."""
        xt = window.transpose(1, 2)
        x = self.embed(xt)
        if self.pos is not None:
            x = x + self.pos
        h = self.head(self.pool(self.blocks(x)))
        if self.residual_pose == "none":
            return h
        if self.residual_pose == "world":
            return h + torch.cat([self._previous(xt, "pos"), self._previous(xt, "quat")], dim=1)
        p = self._previous(xt, "pos") + self.pos_out(h)
        q = self.quat_product(self._previous(xt, "quat"), self.rot_out(h) + self.identity_quat)
        return torch.cat([p, q], dim=1)

    def postprocess(self, raw: torch.Tensor) -> torch.Tensor:
        return normalize_pose(raw, self.eps)

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self.postprocess(self.forward_raw(window))


# The MCU variant: same layer types and depth of attention, a narrower head (~21K
# parameters, ~22 KB int8) so it trains in minutes on two CPU cores. It predicts the pose
# as a correction of the previous pose (residual_pose): regressing absolute positions of a
# 30 m trajectory to centimetres through a ReLU MLP is what the paper's form asks of it.
MCU_KWARGS = dict(embedding_dim=32, ff_dim=64, mlp_dims=(64, 64, 32), dropout=0.1, mlp_dropout=0.1,
                  residual_pose="body")
