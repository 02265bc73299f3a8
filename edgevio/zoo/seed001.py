"""Seed 001: lightweight visual-selective VIO (CBAM visual branch, GRU pose network).

Architecture (section 3, 4.2): a FlowNet-S style visual encoder on two stacked RGB frames
(6 channels, 256 x 512) with BatchNorm, LeakyReLU(0.1) and a CBAM after every downsampling
conv, flattened into a 512-d visual feature; an inertial encoder of three Conv1d over the
11 IMU samples between frames, then one FC to 256-d; a decision (policy) network on
[inertial feature, previous GRU hidden state] whose 2-way logits choose "use visual" (index
0) or "skip" (index 1): Gumbel-softmax (hard, straight-through) in training, a threshold
(p_visual > 0.5) at inference; a skipped visual feature is zero padding; a 2-layer GRU
with 1024 units and a 2-layer MLP regressing 6-DoF (translation, rotation vector).

The paper's configuration reproduces Table 1's parameter count exactly: 44,728,732.
"""

from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F

from edgevio.zoo.blocks import CBAM

# (out_channels, kernel, stride) of FlowNet-S conv1 .. conv6 as used by Visual-Selective-VIO.
PAPER_VISUAL = ((64, 7, 2), (128, 5, 2), (256, 5, 2), (256, 3, 1), (512, 3, 2),
                (512, 3, 1), (512, 3, 2), (512, 3, 1), (1024, 3, 2))
PAPER_VISUAL_DROPOUT = (0.2,) * 8 + (0.5,)


class VisualEncoder(nn.Module):
    def __init__(self, image_hw: tuple[int, int], layers, dropouts, feature_dim: int,
                 cbam_reduction: int):
        super().__init__()
        blocks, c = [], 6
        for (out, k, s), p in zip(layers, dropouts):
            block = [nn.Conv2d(c, out, k, s, padding=(k - 1) // 2, bias=False), nn.BatchNorm2d(out),
                     nn.LeakyReLU(0.1), nn.Dropout(p)]
            if s > 1:  # CBAM after each downsampling layer (section 3)
                block.append(CBAM(out, cbam_reduction))
            blocks.append(nn.Sequential(*block))
            c = out
        self.convs = nn.Sequential(*blocks)
        h, w = image_hw
        for _, k, s in layers:
            h, w = (h + 2 * ((k - 1) // 2) - k) // s + 1, (w + 2 * ((k - 1) // 2) - k) // s + 1
        self.head = nn.Linear(c * h * w, feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(torch.flatten(self.convs(x), 1))


class InertialEncoder(nn.Module):
    def __init__(self, imu_len: int, channels: tuple[int, ...], feature_dim: int, dropout: float):
        super().__init__()
        layers, c = [], 6
        for out in channels:
            layers += [nn.Conv1d(c, out, 3, padding=1), nn.BatchNorm1d(out), nn.LeakyReLU(0.1), nn.Dropout(dropout)]
            c = out
        self.convs = nn.Sequential(*layers)
        self.proj = nn.Linear(c * imu_len, feature_dim)

    def forward(self, imu: torch.Tensor) -> torch.Tensor:  # (B, L, 6)
        return self.proj(torch.flatten(self.convs(imu.transpose(1, 2)), 1))


class PolicyNet(nn.Module):
    def __init__(self, in_dim: int, hidden: tuple[int, int]):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden[0]), nn.LeakyReLU(0.1), nn.BatchNorm1d(hidden[0]),
                                 nn.Linear(hidden[0], hidden[1]), nn.LeakyReLU(0.1), nn.BatchNorm1d(hidden[1]),
                                 nn.Linear(hidden[1], 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class VisualSelectiveVIO(nn.Module):
    """Seed 001 model. forward() is one inference step (export form); forward_sequence trains."""

    input_names = ("image_pair", "imu", "hidden")
    output_names = ("pose", "hidden_out", "use_visual")

    def __init__(self, image_hw: tuple[int, int] = (256, 512), imu_len: int = 11,
                 visual_layers=PAPER_VISUAL, visual_dropout=PAPER_VISUAL_DROPOUT,
                 visual_dim: int = 512, inertial_channels: tuple[int, ...] = (64, 128, 256),
                 inertial_dim: int = 256, imu_dropout: float = 0.0, hidden_size: int = 1024,
                 rnn_layers: int = 2, rnn_dropout: float = 0.2, regressor_dim: int = 128,
                 policy_hidden: tuple[int, int] = (256, 32), cbam_reduction: int = 16):
        super().__init__()
        self.image_hw, self.imu_len = tuple(image_hw), imu_len
        self.hidden_size, self.rnn_layers = hidden_size, rnn_layers
        self.visual = VisualEncoder(self.image_hw, visual_layers, visual_dropout, visual_dim, cbam_reduction)
        self.inertial = InertialEncoder(imu_len, tuple(inertial_channels), inertial_dim, imu_dropout)
        self.policy = PolicyNet(inertial_dim + hidden_size, tuple(policy_hidden))
        self.rnn = nn.GRU(visual_dim + inertial_dim, hidden_size, num_layers=rnn_layers,
                          dropout=rnn_dropout if rnn_layers > 1 else 0.0, batch_first=True)
        self.regressor = nn.Sequential(nn.Linear(hidden_size, regressor_dim), nn.LeakyReLU(0.1),
                                       nn.Linear(regressor_dim, 6))

    @property
    def input_spec(self) -> list[tuple[str, tuple[int, ...]]]:
        h, w = self.image_hw
        return [("image_pair", (1, 6, h, w)), ("imu", (1, self.imu_len, 6)),
                ("hidden", (self.rnn_layers, 1, self.hidden_size))]

    def _step(self, image_pair, fi, hidden, decision):
        fv = self.visual(image_pair) * decision  # zero padding when the encoder is skipped
        out, hidden = self.rnn(torch.cat([fv, fi], dim=-1).unsqueeze(1), hidden)
        return self.regressor(out[:, 0]), hidden

    def forward(self, image_pair: torch.Tensor, imu: torch.Tensor, hidden: torch.Tensor):
        """One step at inference: thresholded decision, (pose, hidden_out, use_visual)."""
        fi = self.inertial(imu)
        logits = self.policy(torch.cat([fi, hidden[-1]], dim=-1))
        use_visual = (logits[:, :1] > logits[:, 1:]).to(fi.dtype)  # p_visual > 0.5
        pose, hidden = self._step(image_pair, fi, hidden, use_visual)
        return pose, hidden, use_visual

    def forward_sequence(self, images: torch.Tensor, imu: torch.Tensor, temperature: float = 1.0,
                         hard: bool = True):
        """Training over (B, S, 6, H, W) images and (B, S, L, 6) IMU.

        Returns poses (B, S, 6), decisions (B, S) in {0, 1} (differentiable through the
        Gumbel-softmax straight-through estimator) and policy logits (B, S, 2). The first
        step always uses the visual encoder (section 4.2).
        """
        b, s = imu.shape[:2]
        hidden = imu.new_zeros(self.rnn_layers, b, self.hidden_size)
        poses, decisions, all_logits = [], [], []
        for t in range(s):
            fi = self.inertial(imu[:, t])
            logits = self.policy(torch.cat([fi, hidden[-1]], dim=-1))
            if t == 0:
                d = fi.new_ones(b, 1)
            elif self.training:
                d = F.gumbel_softmax(logits, tau=temperature, hard=hard, dim=-1)[:, :1]
            else:
                d = (logits[:, :1] > logits[:, 1:]).to(fi.dtype)
            pose, hidden = self._step(images[:, t], fi, hidden, d)
            poses.append(pose)
            decisions.append(d[:, 0])
            all_logits.append(logits)
        return torch.stack(poses, 1), torch.stack(decisions, 1), torch.stack(all_logits, 1)


# MCU scale: 64 x 128 image pairs, narrow convs, 64-unit GRU (section 3 layout kept).
MCU_KWARGS = dict(
    image_hw=(64, 128),
    visual_layers=((16, 7, 2), (32, 5, 2), (64, 3, 2), (64, 3, 1), (64, 3, 2)),
    visual_dropout=(0.1,) * 5,
    visual_dim=64, inertial_channels=(16, 32, 32), inertial_dim=32, hidden_size=64,
    regressor_dim=32, policy_hidden=(32, 16), cbam_reduction=4,
)
