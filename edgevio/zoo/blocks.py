"""Reusable building blocks of the zoo models (attention, CBAM, deploy-time affine).

Tensors are channels-first, (B, C, T) for sequences and (B, C, H, W) for images, so every
per-timestep dense layer is a 1x1 Conv: the op the NPU's CONV_ACC runs natively.

ConvSelfAttention is the one CSA block (seed 000, REFERENCE.md section 3); the graph
rewrite work reuses it, so its submodule names (value, query, score, mix, out) are stable.
SoftmaxSelfAttention is standard scaled dot-product attention over the same layout: the
starting point of the rewrite path (it has dynamic MatMuls and a Softmax by design).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class ConvSelfAttention(nn.Module):
    """Convolutional self-attention over a (B, dim, T) sequence with static length T.

    V = depthwise conv_k(X); Q = 1x1 conv(V) to T channels, shape (B, T, T); K = Q^T;
    A = sigmoid(1x1 conv(Q * K)) back to `dim` channels; Y = 1x1 conv(1x1 conv(V * A)).
    Only Conv, depthwise Conv, Mul (two runtime inputs), Sigmoid and a Transpose: all NPU
    ops. It is its own layer, not a re-expression of softmax attention.
    """

    def __init__(self, dim: int, seq_len: int, kernel_size: int = 5):
        super().__init__()
        if kernel_size % 2 != 1:
            # 'same' padding for an even kernel needs an asymmetric Pad; keep the graph plain.
            raise ValueError(f"CSA kernel_size must be odd, got {kernel_size}")
        self.seq_len = seq_len
        self.value = nn.Conv1d(dim, dim, kernel_size, padding=kernel_size // 2, groups=dim)
        self.query = nn.Conv1d(dim, seq_len, 1)
        self.score = nn.Conv1d(seq_len, dim, 1)
        self.mix = nn.Conv1d(dim, dim, 1)
        self.out = nn.Conv1d(dim, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.value(x)                     # (B, dim, T)
        q = self.query(v)                     # (B, T, T): one channel per time step
        k = q.transpose(1, 2)                 # K = Q^T
        a = torch.sigmoid(self.score(q * k))  # (B, dim, T) gates
        return self.out(self.mix(v * a))


class SoftmaxSelfAttention(nn.Module):
    """Multi-head softmax(Q K^T / sqrt(d)) V over a (B, dim, T) sequence.

    The 1/sqrt(d) scale is a constant Mul on Q (not a Div), so the rewrite path only has to
    deal with the two dynamic MatMuls and the Softmax.
    """

    def __init__(self, dim: int, num_heads: int = 2):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.query = nn.Conv1d(dim, dim, 1)
        self.key = nn.Conv1d(dim, dim, 1)
        self.value = nn.Conv1d(dim, dim, 1)
        self.out = nn.Conv1d(dim, dim, 1)
        self.scale = 1.0 / math.sqrt(self.head_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, d, t = x.shape
        h, dh = self.num_heads, self.head_dim
        q = (self.query(x) * self.scale).reshape(b, h, dh, t)   # 4-D at most
        k = self.key(x).reshape(b, h, dh, t)
        v = self.value(x).reshape(b, h, dh, t)
        scores = torch.matmul(q.transpose(2, 3), k)             # (B, h, T, T)
        p = torch.softmax(scores, dim=-1)
        y = torch.matmul(v, p.transpose(2, 3))                  # (B, h, dh, T)
        return self.out(y.reshape(b, d, t))


class EncoderBlock(nn.Module):
    """Post-norm transformer encoder block: x = N(x + A(x)); x = N(x + FF(x)).

    BatchNorm instead of LayerNorm (seed 000 Table V: use_batch_norm=True): in eval it is a
    per-channel affine that export turns into a constant Mul + Add, while LayerNorm needs
    a runtime mean/variance the NPU does not have.
    """

    def __init__(self, dim: int, ff_dim: int, attention: nn.Module, dropout: float = 0.0,
                 use_batch_norm: bool = True):
        super().__init__()
        self.attention = attention
        self.drop1 = nn.Dropout(dropout)
        self.norm1 = nn.BatchNorm1d(dim) if use_batch_norm else nn.Identity()
        self.ff = nn.Sequential(nn.Conv1d(dim, ff_dim, 1), nn.ReLU(), nn.Dropout(dropout),
                                nn.Conv1d(ff_dim, dim, 1))
        self.drop2 = nn.Dropout(dropout)
        self.norm2 = nn.BatchNorm1d(dim) if use_batch_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.drop1(self.attention(x)))
        return self.norm2(x + self.drop2(self.ff(x)))


class ChannelAffine(nn.Module):
    """y = x * scale + shift per channel (axis 1): an eval-mode BatchNorm as plain Mul + Add."""

    def __init__(self, scale: torch.Tensor, shift: torch.Tensor):
        super().__init__()
        self.register_buffer("scale", scale.detach().clone().reshape(-1))
        self.register_buffer("shift", shift.detach().clone().reshape(-1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # BatchNorm1d sees (B, C) and (B, C, L); broadcast over whatever follows axis 1.
        shape = (1, -1) + (1,) * (x.dim() - 2)
        return x * self.scale.reshape(shape) + self.shift.reshape(shape)

    @classmethod
    def from_batchnorm(cls, bn: nn.modules.batchnorm._BatchNorm) -> "ChannelAffine":
        inv = torch.rsqrt(bn.running_var + bn.eps)
        gamma = bn.weight if bn.affine else torch.ones_like(inv)
        beta = bn.bias if bn.affine else torch.zeros_like(inv)
        scale = gamma * inv
        return cls(scale, beta - bn.running_mean * scale)


class BilinearForm(nn.Module):
    """out_k = sum over terms (k, i, j, c) of c * a_i * b_j for (B, n) vectors, from NPU ops only.

    The QuaternionProduct pattern for any bilinear map (cross products, quadratic forms
    such as a rotation matrix row of a quaternion): two constant spreading Gemms, one Mul of
    two runtime tensors of equal shape, one constant combining Gemm.
    """

    def __init__(self, n_a: int, n_b: int, n_out: int, terms):
        super().__init__()
        terms = list(terms)
        spread_a, spread_b = torch.zeros(len(terms), n_a), torch.zeros(len(terms), n_b)
        combine = torch.zeros(n_out, len(terms))
        for slot, (out, i, j, c) in enumerate(terms):
            spread_a[slot, i] = 1.0
            spread_b[slot, j] = 1.0
            combine[out, slot] = float(c)
        self.register_buffer("spread_a", spread_a)
        self.register_buffer("spread_b", spread_b)
        self.register_buffer("combine", combine)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        f = nn.functional.linear
        return f(f(a, self.spread_a) * f(b, self.spread_b), self.combine)


class QuaternionProduct(BilinearForm):
    """Hamilton product a * b of (B, 4) xyzw quaternions from NPU ops only.

    Both operands are spread to the 16 pairwise slots by constant Gemms, multiplied
    elementwise (a Mul of two runtime tensors of equal shape, no broadcasting) and summed
    with the product's signs by a third constant Gemm.
    """

    # (output component, a index, b index, sign) for xyzw order
    _TERMS = [(0, 3, 0, 1), (0, 0, 3, 1), (0, 1, 2, 1), (0, 2, 1, -1),
              (1, 3, 1, 1), (1, 0, 2, -1), (1, 1, 3, 1), (1, 2, 0, 1),
              (2, 3, 2, 1), (2, 0, 1, 1), (2, 1, 0, -1), (2, 2, 3, 1),
              (3, 3, 3, 1), (3, 0, 0, -1), (3, 1, 1, -1), (3, 2, 2, -1)]

    def __init__(self):
        super().__init__(4, 4, 4, self._TERMS)


# (output, i, j, coefficient) terms for BilinearForm:
CROSS_TERMS = [(0, 1, 2, 1), (0, 2, 1, -1), (1, 2, 0, 1), (1, 0, 2, -1), (2, 0, 1, 1), (2, 1, 0, -1)]
# R(q)^T e_z for a unit xyzw quaternion q (a = b = q): the world up axis in the body frame.
BODY_UP_TERMS = [(0, 0, 2, 2), (0, 3, 1, -2), (1, 1, 2, 2), (1, 3, 0, 2),
                 (2, 3, 3, 1), (2, 0, 0, -1), (2, 1, 1, -1), (2, 2, 2, 1)]


class ChannelGate(nn.Module):
    """CBAM channel attention: sigmoid(MLP(avgpool F) + MLP(maxpool F)) (seed 001 eq. 1)."""

    def __init__(self, channels: int, reduction: int = 16):
        super().__init__()
        hidden = max(1, channels // reduction)
        # Linear layers with bias, as in the reference CBAM code (its parameter count
        # reproduces seed 001 Table 1: CBAM adds exactly 210,612 parameters).
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(channels, hidden), nn.ReLU(),
                                 nn.Linear(hidden, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        avg = self.mlp(torch.nn.functional.adaptive_avg_pool2d(x, 1))
        mx = self.mlp(torch.nn.functional.adaptive_max_pool2d(x, 1))
        return x * torch.sigmoid(avg + mx).unsqueeze(-1).unsqueeze(-1)


class SpatialGate(nn.Module):
    """CBAM spatial attention: sigmoid(BN(conv7x7([mean_c F; max_c F]))) (seed 001 eq. 2)."""

    def __init__(self, kernel_size: int = 7):
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2, bias=False)
        self.bn = nn.BatchNorm2d(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.bn(self.conv(pooled)))


class CBAM(nn.Module):
    """Convolutional Block Attention Module: channel gate then spatial gate."""

    def __init__(self, channels: int, reduction: int = 16, kernel_size: int = 7):
        super().__init__()
        self.channel = ChannelGate(channels, reduction)
        self.spatial = SpatialGate(kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.spatial(self.channel(x))
