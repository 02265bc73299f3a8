"""Small torch models (fixed seeds) used by the tests, the benchmarks and the golden files.

Each covers an op family the quantizer and the back ends must get right: a 1-D conv net,
an MLP, a residual Add of two differently scaled branches, a Concat of two scales, a 2-D
depthwise net with pools, and an attention-like gate (Mul of two runtime tensors, Sigmoid).
`export(name, path)` writes the float ONNX model; `calibration(name, n, seed)` its inputs.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np


def _torch():
    import torch
    from torch import nn

    return torch, nn


def build(name: str):
    torch, nn = _torch()
    torch.manual_seed(sum(map(ord, name)))

    class Conv1dNet(nn.Module):  # (1, 6, 50): an IMU window
        def __init__(self):
            super().__init__()
            self.c1 = nn.Conv1d(6, 16, 5, padding=2)
            self.bn = nn.BatchNorm1d(16)
            self.c2 = nn.Conv1d(16, 24, 5, stride=2)
            self.c3 = nn.Conv1d(24, 24, 3, padding=1, groups=24)
            self.fc = nn.Linear(24, 6)

        def forward(self, x):
            x = torch.relu(self.bn(self.c1(x)))
            x = nn.functional.leaky_relu(self.c2(x), 0.1)
            x = torch.clamp(self.c3(x), 0.0, 6.0)
            return self.fc(x.mean(dim=2))

    class MLP(nn.Module):  # (1, 17)
        def __init__(self):
            super().__init__()
            self.net = nn.Sequential(nn.Linear(17, 64), nn.ReLU(), nn.Linear(64, 48), nn.Tanh(),
                                     nn.Linear(48, 32), nn.Hardswish(), nn.Linear(32, 7))

        def forward(self, x):
            return self.net(x)

    class ResidualAdd(nn.Module):  # (1, 8, 12, 12): two branches of very different ranges
        def __init__(self):
            super().__init__()
            self.a = nn.Conv2d(8, 8, 3, padding=1)
            self.b = nn.Conv2d(8, 8, 1)

        def forward(self, x):
            return torch.relu(self.a(x) * 4.0 + self.b(x) - x * 0.5)

    class ConcatScales(nn.Module):  # (1, 4, 16, 16)
        def __init__(self):
            super().__init__()
            self.a = nn.Conv2d(4, 6, 3, padding=1)
            self.b = nn.Conv2d(4, 5, 1)

        def forward(self, x):
            y = torch.cat([torch.sigmoid(self.a(x)), self.b(x) * 10.0], dim=1)
            return nn.functional.avg_pool2d(y, 2)

    class DepthwisePools(nn.Module):  # (1, 3, 24, 24)
        def __init__(self):
            super().__init__()
            self.stem = nn.Conv2d(3, 16, 3, stride=2, padding=1)
            self.bn = nn.BatchNorm2d(16)
            self.dw = nn.Conv2d(16, 16, 3, padding=1, groups=16)
            self.pw = nn.Conv2d(16, 24, 1)
            self.fc = nn.Linear(24, 5)

        def forward(self, x):
            x = nn.functional.relu6(self.bn(self.stem(x)))
            x = nn.functional.max_pool2d(torch.relu(self.dw(x)), 2)
            x = nn.functional.avg_pool2d(self.pw(x), 3, stride=1, padding=1)
            x = nn.functional.adaptive_avg_pool2d(x, 1).flatten(1)
            return torch.softmax(self.fc(x), dim=1)

    class GatedTemporal(nn.Module):  # (1, 50, 17): a CSA-like gate, channels-last input
        def __init__(self):
            super().__init__()
            self.embed = nn.Conv1d(17, 32, 1)
            self.dw = nn.Conv1d(32, 32, 3, padding=1, groups=32)
            self.gate = nn.Conv1d(32, 32, 1)
            self.out = nn.Linear(32, 7)

        def forward(self, x):
            v = self.dw(self.embed(x.transpose(1, 2)))
            y = v * torch.sigmoid(self.gate(v)) + v
            return self.out(y.mean(dim=2))

    models = {"conv1d": Conv1dNet, "mlp": MLP, "residual_add": ResidualAdd, "concat_scales": ConcatScales,
              "depthwise_pools": DepthwisePools, "gated_temporal": GatedTemporal}
    if name not in models:
        raise KeyError(name)
    model = models[name]()
    # give batch norms non-trivial statistics so folding is exercised
    for m in model.modules():
        if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return model.eval()


INPUT_SHAPES = {
    "conv1d": (6, 50), "mlp": (17,), "residual_add": (8, 12, 12), "concat_scales": (4, 16, 16),
    "depthwise_pools": (3, 24, 24), "gated_temporal": (50, 17),
}
NAMES = tuple(INPUT_SHAPES)


def export(name: str, path: str | Path | None = None, opset: int = 17) -> bytes:
    """Export test model `name` to ONNX (batch 1, static shapes); returns the bytes."""
    torch, _ = _torch()
    model = build(name)
    x = torch.zeros((1,) + INPUT_SHAPES[name])
    buf = io.BytesIO()
    torch.onnx.export(model, (x,), buf, input_names=["x"], output_names=["y"], opset_version=opset, dynamo=False)
    data = buf.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data


def calibration(name: str, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Smooth-ish random inputs with channel-dependent ranges (samples first)."""
    rng = np.random.default_rng(seed)
    shape = (n,) + INPUT_SHAPES[name]
    x = rng.standard_normal(shape).astype(np.float32)
    gain = np.linspace(0.5, 2.0, shape[1], dtype=np.float32).reshape((1, shape[1]) + (1,) * (len(shape) - 2))
    return {"x": (x * gain).astype(np.float32)}
