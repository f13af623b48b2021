"""Efficient attention (Shen et al., "Efficient Attention: Attention with Linear Complexities", WACV 2021), the
global-context block of FGF-Net (via HVP-Net).

Per head, with queries Q, keys K (d_k x N) and values V (d_v x N) from 1x1 convolutions:
    E = V softmax_N(K)^T softmax_C(Q)
keys are normalised by a softmax over the points, queries by a softmax over their channels; the d_k x d_v context
softmax_N(K) V^T replaces the N x N attention map, so the cost is linear in N. The heads' outputs are concatenated
and re-projected by a 1x1 convolution (the caller adds the residual).
"""

from __future__ import annotations

import torch
from torch import nn

from lpr_core.errors import ConfigError


class EfficientAttention(nn.Module):
    """Multi-head efficient attention over points: (B, C, N) -> (B, C, N) (re-projected, without the residual)."""

    def __init__(self, channels: int, heads: int = 1, key_channels: int | None = None, value_channels: int | None = None) -> None:
        super().__init__()
        key_channels = key_channels or channels
        value_channels = value_channels or channels
        if heads < 1 or key_channels % heads or value_channels % heads:
            raise ConfigError(f"efficient attention: {heads} heads must divide key ({key_channels}) and value "
                              f"({value_channels}) channels")
        self.heads, self.key_channels, self.value_channels = heads, key_channels, value_channels
        self.queries = nn.Conv1d(channels, key_channels, 1)
        self.keys = nn.Conv1d(channels, key_channels, 1)
        self.values = nn.Conv1d(channels, value_channels, 1)
        self.reprojection = nn.Conv1d(value_channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, _, N = x.shape
        h = self.heads
        q = self.queries(x).view(B, h, self.key_channels // h, N).softmax(dim=2)  # over each head's channels
        k = self.keys(x).view(B, h, self.key_channels // h, N).softmax(dim=3)  # over the points
        v = self.values(x).view(B, h, self.value_channels // h, N)
        context = k @ v.transpose(2, 3)  # (B, h, d_k, d_v)
        attended = context.transpose(2, 3) @ q  # (B, h, d_v, N)
        return self.reprojection(attended.reshape(B, self.value_channels, N))
