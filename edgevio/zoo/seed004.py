"""Seed 004: VO ResNet, DroneLSTM IO and their VIO fusion (RBE/CS549 project 4).

Section III: VO_ResNet = conv + BatchNorm, residual blocks, adaptive pooling and FC layers
that concatenate an additional input (here the previous pose); DroneLSTM = a multi-layer
LSTM on the IMU sequence with one FC branch for position and one for orientation, merged
into [p (3), q (4, xyzw)]; VIO Net fuses both encoders' features. Layer widths are not
stated and are chosen MCU-small. The paper's rotation loss ||Q1 pinv(Q2)|| is constant for
unit quaternions; train uses the geodesic or cosine quaternion loss instead.
Outputs carry a raw quaternion in the exported graph (forward_raw), like seed 000.
"""

from __future__ import annotations

import torch
from torch import nn

from edgevio.zoo.backbones import BasicBlock
from edgevio.zoo.postprocess import normalize_pose


class _PoseOutput(nn.Module):
    """Mixin: forward = normalize_pose(forward_raw); export keeps only forward_raw."""

    output_names = ("pose",)

    def forward(self, *inputs):
        return normalize_pose(self.forward_raw(*inputs))


class ResNetEncoder(nn.Module):
    def __init__(self, widths=(32, 64, 128)):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(6, widths[0], 7, 2, 3, bias=False), nn.BatchNorm2d(widths[0]), nn.ReLU())
        blocks, c = [], widths[0]
        for i, w in enumerate(widths):
            blocks.append(BasicBlock(c, w, 1 if i == 0 else 2))
            c = w
        self.blocks = nn.Sequential(*blocks)
        self.dim = c

    def forward(self, x):
        return self.blocks(self.stem(x)).mean(dim=(2, 3))


class VOResNet(_PoseOutput, nn.Module):
    input_names = ("image_pair", "prev_pose")

    def __init__(self, image_hw=(64, 64), widths=(32, 64, 128), fc_dim: int = 128, dropout: float = 0.2):
        super().__init__()
        self.image_hw = tuple(image_hw)
        self.encoder = ResNetEncoder(tuple(widths))
        self.fc1 = nn.Sequential(nn.Linear(self.encoder.dim, fc_dim), nn.ReLU(), nn.Dropout(dropout))
        self.fc2 = nn.Sequential(nn.Linear(fc_dim + 7, 64), nn.ReLU(), nn.Linear(64, 7))

    @property
    def input_spec(self):
        return [("image_pair", (1, 6) + self.image_hw), ("prev_pose", (1, 7))]

    def forward_raw(self, image_pair, prev_pose):
        return self.fc2(torch.cat([self.fc1(self.encoder(image_pair)), prev_pose], dim=-1))


class DroneLSTM(_PoseOutput, nn.Module):
    input_names = ("imu",)

    def __init__(self, imu_len: int = 50, hidden: int = 128, layers: int = 2):
        super().__init__()
        self.imu_len = imu_len
        self.lstm = nn.LSTM(6, hidden, num_layers=layers, batch_first=True)
        self.fc_pos = nn.Sequential(nn.Linear(hidden, 64), nn.ReLU(), nn.Linear(64, 3))
        self.fc_ori = nn.Sequential(nn.Linear(hidden, 64), nn.ReLU(), nn.Linear(64, 4))

    @property
    def input_spec(self):
        return [("imu", (1, self.imu_len, 6))]

    def features(self, imu):
        out, _ = self.lstm(imu)
        return out[:, -1]

    def forward_raw(self, imu):
        h = self.features(imu)
        return torch.cat([self.fc_pos(h), self.fc_ori(h)], dim=-1)


class VIONet(_PoseOutput, nn.Module):
    input_names = ("image_pair", "imu")

    def __init__(self, image_hw=(64, 64), imu_len: int = 50, widths=(32, 64, 128), hidden: int = 128):
        super().__init__()
        self.image_hw, self.imu_len = tuple(image_hw), imu_len
        self.visual = ResNetEncoder(tuple(widths))
        self.lstm = nn.LSTM(6, hidden, num_layers=2, batch_first=True)
        self.fuse = nn.Sequential(nn.Linear(self.visual.dim + hidden, 128), nn.ReLU(), nn.Linear(128, 7))

    @property
    def input_spec(self):
        return [("image_pair", (1, 6) + self.image_hw), ("imu", (1, self.imu_len, 6))]

    def forward_raw(self, image_pair, imu):
        out, _ = self.lstm(imu)
        return self.fuse(torch.cat([self.visual(image_pair), out[:, -1]], dim=-1))
