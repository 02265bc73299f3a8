"""Seed 002: end-to-end VO, IO and VIO networks (Mane, Shirke, Akinyele; RBE/CS549).

Section IV-B, as written:
- VO: conv layers from 32 to 512 channels, each with BatchNorm, ReLU and 2x2 max-pooling,
  then an LSTM over the frame sequence and a linear layer to a 6-D pose per step.
- IO: three Conv1d with kernels (5, 5, 3) and channels (32, 64, 128), each followed by
  BatchNorm, ReLU, max-pool 2 and dropout 0.1; an LSTM with 2 layers, input 128, hidden 64,
  dropout 0.1; FC 64 -> 32, ReLU, dropout 0.1; FC 32 -> 6.
- VIO: a visual encoder on 6-channel image pairs (convs 64, 128, 256, 512, FC 256, FC 6)
  and the inertial encoder above (LSTM 64, FC 32, FC 6); a fusion layer of 64 units on
  the two 6-D outputs, then the 6-D pose (translation, rotation vector).
Image sizes are not given (Blender renders); the defaults here are MCU-scale 64 x 64.
The paper's loss (cosine embedding on quaternions) had its sign wrong (section V); the
train package has a sign-correct, antipodal-invariant cosine loss.
"""

from __future__ import annotations

import torch
from torch import nn


def _conv_pool_stack(cin: int, channels: tuple[int, ...], k: int = 3) -> nn.Sequential:
    layers: list[nn.Module] = []
    for c in channels:
        layers += [nn.Conv2d(cin, c, k, padding=k // 2, bias=False), nn.BatchNorm2d(c), nn.ReLU(), nn.MaxPool2d(2)]
        cin = c
    return nn.Sequential(*layers)


class InertialOdometry(nn.Module):
    """IO network: (B, L, 6) IMU window -> (B, 6)."""

    input_names = ("imu",)
    output_names = ("pose",)

    def __init__(self, imu_len: int = 100, channels=(32, 64, 128), kernels=(5, 5, 3),
                 hidden: int = 64, lstm_layers: int = 2, fc_dim: int = 32, dropout: float = 0.1,
                 out_dim: int = 6):
        super().__init__()
        self.imu_len = imu_len
        layers: list[nn.Module] = []
        cin = 6
        for c, k in zip(channels, kernels):
            layers += [nn.Conv1d(cin, c, k, padding=k // 2), nn.BatchNorm1d(c), nn.ReLU(), nn.MaxPool1d(2),
                       nn.Dropout(dropout)]
            cin = c
        self.convs = nn.Sequential(*layers)
        self.lstm = nn.LSTM(cin, hidden, num_layers=lstm_layers, dropout=dropout, batch_first=True)
        self.head = nn.Sequential(nn.Linear(hidden, fc_dim), nn.ReLU(), nn.Dropout(dropout),
                                  nn.Linear(fc_dim, out_dim))

    @property
    def input_spec(self):
        return [("imu", (1, self.imu_len, 6))]

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        x = self.convs(imu.transpose(1, 2)).transpose(1, 2)  # (B, L/8, 128)
        out, _ = self.lstm(x)
        return self.head(out[:, -1])


class VisualOdometry(nn.Module):
    """VO network: (B, S, 6, H, W) image pairs -> (B, S, 6) poses."""

    input_names = ("image_pairs",)
    output_names = ("poses",)

    def __init__(self, seq_len: int = 4, image_hw=(64, 64), channels=(32, 64, 128, 256, 512),
                 hidden: int = 128):
        super().__init__()
        self.seq_len, self.image_hw = seq_len, tuple(image_hw)
        self.encoder = _conv_pool_stack(6, tuple(channels))
        self.lstm = nn.LSTM(channels[-1], hidden, batch_first=True)
        self.head = nn.Linear(hidden, 6)

    @property
    def input_spec(self):
        return [("image_pairs", (1, self.seq_len, 6) + self.image_hw)]

    def forward(self, image_pairs: torch.Tensor) -> torch.Tensor:
        b, s = image_pairs.shape[:2]
        f = self.encoder(image_pairs.flatten(0, 1)).mean(dim=(2, 3))   # global average pool
        out, _ = self.lstm(f.reshape(b, s, -1))
        return self.head(out)


class VisualInertialOdometry(nn.Module):
    """VIO network: image pair (B, 6, H, W) + IMU window (B, L, 6) -> (B, 6)."""

    input_names = ("image_pair", "imu")
    output_names = ("pose",)

    def __init__(self, image_hw=(64, 64), imu_len: int = 100, visual_channels=(64, 128, 256, 512),
                 fusion_dim: int = 64):
        super().__init__()
        self.image_hw, self.imu_len = tuple(image_hw), imu_len
        self.visual = _conv_pool_stack(6, tuple(visual_channels))
        self.visual_head = nn.Sequential(nn.Linear(visual_channels[-1], 256), nn.ReLU(), nn.Linear(256, 6))
        self.inertial = InertialOdometry(imu_len=imu_len, lstm_layers=1, dropout=0.0)
        self.fusion = nn.Sequential(nn.Linear(12, fusion_dim), nn.ReLU(), nn.Linear(fusion_dim, 6))

    @property
    def input_spec(self):
        return [("image_pair", (1, 6) + self.image_hw), ("imu", (1, self.imu_len, 6))]

    def forward(self, image_pair: torch.Tensor, imu: torch.Tensor) -> torch.Tensor:
        v = self.visual_head(self.visual(image_pair).mean(dim=(2, 3)))
        return self.fusion(torch.cat([v, self.inertial(imu)], dim=-1))
