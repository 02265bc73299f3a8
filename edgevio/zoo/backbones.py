"""Image backbones written out here (torchvision is not a dependency).

MobileNetV3 (Howard et al. 2019, small and large configurations) and ResNet18 (He et al.
2016) follow the published layer tables; with a 1000-class classifier their parameter
counts equal torchvision's (2,542,856 / 5,483,032 / 11,689,512), which the tests check.
`features(x)` returns the pooled feature vector that task heads attach to.
"""

from __future__ import annotations

from torch import nn
import torch


def _make_divisible(v: float, divisor: int = 8) -> int:
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    return new_v + divisor if new_v < 0.9 * v else new_v


class ConvBNAct(nn.Sequential):
    def __init__(self, cin, cout, k, s=1, groups=1, act: type[nn.Module] | None = nn.ReLU):
        layers = [nn.Conv2d(cin, cout, k, s, (k - 1) // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
        if act is not None:
            layers.append(act())
        super().__init__(*layers)


class SqueezeExcite(nn.Module):
    def __init__(self, channels: int, squeeze: int):
        super().__init__()
        self.fc1 = nn.Conv2d(channels, squeeze, 1)
        self.fc2 = nn.Conv2d(squeeze, channels, 1)

    def forward(self, x):
        s = nn.functional.adaptive_avg_pool2d(x, 1)
        return x * nn.functional.hardsigmoid(self.fc2(nn.functional.relu(self.fc1(s))))


class InvertedResidual(nn.Module):
    def __init__(self, cin, k, exp, cout, se, act, stride):
        super().__init__()
        layers: list[nn.Module] = []
        if exp != cin:
            layers.append(ConvBNAct(cin, exp, 1, act=act))
        layers.append(ConvBNAct(exp, exp, k, stride, groups=exp, act=act))
        if se:
            layers.append(SqueezeExcite(exp, _make_divisible(exp // 4)))
        layers.append(ConvBNAct(exp, cout, 1, act=None))
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = self.block(x)
        return x + y if self.residual else y


# (kernel, expansion, out, squeeze-excite, activation, stride), MobileNetV3 Tables 1 and 2.
_V3 = {
    "small": ([(3, 16, 16, True, "RE", 2), (3, 72, 24, False, "RE", 2), (3, 88, 24, False, "RE", 1),
               (5, 96, 40, True, "HS", 2), (5, 240, 40, True, "HS", 1), (5, 240, 40, True, "HS", 1),
               (5, 120, 48, True, "HS", 1), (5, 144, 48, True, "HS", 1), (5, 288, 96, True, "HS", 2),
               (5, 576, 96, True, "HS", 1), (5, 576, 96, True, "HS", 1)], 1024),
    "large": ([(3, 16, 16, False, "RE", 1), (3, 64, 24, False, "RE", 2), (3, 72, 24, False, "RE", 1),
               (5, 72, 40, True, "RE", 2), (5, 120, 40, True, "RE", 1), (5, 120, 40, True, "RE", 1),
               (3, 240, 80, False, "HS", 2), (3, 200, 80, False, "HS", 1), (3, 184, 80, False, "HS", 1),
               (3, 184, 80, False, "HS", 1), (3, 480, 112, True, "HS", 1), (3, 672, 112, True, "HS", 1),
               (5, 672, 160, True, "HS", 2), (5, 960, 160, True, "HS", 1), (5, 960, 160, True, "HS", 1)], 1280),
}


class MobileNetV3(nn.Module):
    def __init__(self, arch: str = "small", width_mult: float = 1.0, num_classes: int = 0,
                 dropout: float = 0.2):
        super().__init__()
        table, last = _V3[arch]
        act = {"RE": nn.ReLU, "HS": nn.Hardswish}
        c = _make_divisible(16 * width_mult)
        layers: list[nn.Module] = [ConvBNAct(3, c, 3, 2, act=nn.Hardswish)]
        for k, exp, out, se, a, s in table:
            exp, out = _make_divisible(exp * width_mult), _make_divisible(out * width_mult)
            layers.append(InvertedResidual(c, k, exp, out, se, act[a], s))
            c = out
        layers.append(ConvBNAct(c, 6 * c, 1, act=nn.Hardswish))
        self.body = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        # The pre-classifier Linear + Hardswish is part of the backbone: it is what the
        # task heads replace only the last layer after (seed 003 section V-A).
        self.feature_dim = last if width_mult <= 1.0 else _make_divisible(last * width_mult)
        self.neck = nn.Sequential(nn.Linear(6 * c, self.feature_dim), nn.Hardswish(), nn.Dropout(dropout))
        self.classifier = nn.Linear(self.feature_dim, num_classes) if num_classes else None

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.neck(torch.flatten(self.pool(self.body(x)), 1))

    def forward(self, x):
        f = self.features(x)
        return self.classifier(f) if self.classifier is not None else f


class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = ConvBNAct(cin, cout, 3, stride)
        self.conv2 = ConvBNAct(cout, cout, 3, act=None)
        self.down = ConvBNAct(cin, cout, 1, stride, act=None) if stride != 1 or cin != cout else None

    def forward(self, x):
        idn = x if self.down is None else self.down(x)
        return nn.functional.relu(self.conv2(self.conv1(x)) + idn)


class ResNet18(nn.Module):
    def __init__(self, width: int = 64, num_classes: int = 0):
        super().__init__()
        w = width
        self.stem = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, c = [], w
        for i, mult in enumerate((1, 2, 4, 8)):
            out = w * mult
            stages += [BasicBlock(c, out, 1 if i == 0 else 2), BasicBlock(out, out, 1)]
            c = out
        self.stages = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.feature_dim = c
        self.classifier = nn.Linear(c, num_classes) if num_classes else None

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.pool(self.stages(self.stem(x))), 1)

    def forward(self, x):
        f = self.features(x)
        return self.classifier(f) if self.classifier is not None else f
