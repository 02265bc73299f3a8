"""Seed 003: DC-DOES, roll and pitch from two camera images side by side (Russo et al.).

The two views (forward and 90 degrees left) are each resized to 224 x 224 and placed side by
side along the width, giving one (3, 224, 448) input; a single backbone (ResNet18 or
MobileNetV3) feeds two separate FC heads, one for roll and one for pitch (section III-B),
trained with L = MSE(roll) + MSE(pitch) (eqs. 1-3) on standardized targets.
Paper figures (Table 2): ResNet18 TP = 11M, MAE 1.70 / 1.21 deg; MobileNet TP = 4M,
MAE 1.80 / 1.38 deg (4M matches MobileNetV3-large less its classifier; -small is 1.5M).
"""

from __future__ import annotations

import torch
from torch import nn

from edgevio.zoo.backbones import MobileNetV3, ResNet18


class DCDOES(nn.Module):
    input_names = ("images",)
    output_names = ("roll", "pitch")

    def __init__(self, backbone: str = "resnet18", image_hw: tuple[int, int] = (224, 224),
                 width_mult: float = 1.0):
        super().__init__()
        self.image_hw = tuple(image_hw)
        if backbone == "resnet18":
            self.backbone = ResNet18(width=int(64 * width_mult))
        elif backbone in ("mobilenetv3_small", "mobilenetv3_large"):
            self.backbone = MobileNetV3(backbone.split("_")[1], width_mult=width_mult)
        else:
            raise ValueError(f"unknown DC-DOES backbone {backbone!r}")
        self.roll_head = nn.Linear(self.backbone.feature_dim, 1)
        self.pitch_head = nn.Linear(self.backbone.feature_dim, 1)

    @property
    def input_spec(self) -> list[tuple[str, tuple[int, ...]]]:
        h, w = self.image_hw
        return [("images", (1, 3, h, 2 * w))]  # two views side by side

    def forward(self, images: torch.Tensor):
        f = self.backbone.features(images)
        return self.roll_head(f), self.pitch_head(f)
