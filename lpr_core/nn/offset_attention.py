"""Grouped offset attention (MPOE-Net, sec. III-B): self-attention over all points of a stage whose query and key
maps come from group-wise 1x1 convolutions, with PCT's offset (Laplacian-like) residual.

    Q = GConv_q(F), K = GConv_k(F)      group-wise 1x1 convs (G groups): C*C/G weights each instead of C*C
    V = Conv_v(F)                       a plain 1x1 conv
    W = sum_g Q_g K_g^T                 Q_g, K_g: the g-th C/G channels; the sum over groups is Q K^T
    A = softmax(W / sqrt(C)) V          softmax over the keys, C = the query map's width
    out = LBR(A - F) + F                the offset: Conv1d + BN + ReLU on A - F [R PCT, Guo et al. 2021], then F

Since sum_g Q_g K_g^T equals the full product Q K^T, the whole map is one fused scaled-dot-product attention
(torch's flash kernel on CPU and CUDA): the m x m matrix (2048 x 2048 at MPOE-Net's first stage, 16 MB a cloud)
is never stored, and its cost is the two m x m x C products plus the exponentials.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from lpr_core.errors import ConfigError


class GroupedOffsetAttention(nn.Module):
    """Grouped offset attention over (B, C, N) features -> (B, C, N)."""

    def __init__(self, channels: int, groups: int = 8) -> None:
        super().__init__()
        if channels < 1 or groups < 1 or channels % groups:
            raise ConfigError(f"GroupedOffsetAttention: channels ({channels}) must be a positive multiple of "
                              f"groups ({groups})")
        self.channels = channels
        self.groups = groups
        self.q_conv = nn.Conv1d(channels, channels, 1, groups=groups, bias=False)
        self.k_conv = nn.Conv1d(channels, channels, 1, groups=groups, bias=False)
        self.v_conv = nn.Conv1d(channels, channels, 1)
        self.trans_conv = nn.Conv1d(channels, channels, 1, bias=False)
        self.trans_bn = nn.BatchNorm1d(channels)

    def attend(self, feats: torch.Tensor) -> torch.Tensor:
        """A = softmax(Q K^T / sqrt(C)) V as (B, C, N): the attention output before the offset."""
        # (B, 1, N, C), contiguous: the fused kernel is ~4x slower on transposed views
        q, k, v = (conv(feats).transpose(1, 2).contiguous().unsqueeze(1) for conv in (self.q_conv, self.k_conv, self.v_conv))
        out = nn.functional.scaled_dot_product_attention(q, k, v, scale=1.0 / math.sqrt(self.channels))
        return out.squeeze(1).transpose(1, 2)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        if feats.dim() != 3 or feats.shape[1] != self.channels:
            raise ConfigError(f"GroupedOffsetAttention({self.channels}) takes (B, {self.channels}, N) features, "
                              f"got {tuple(feats.shape)}")
        offset = self.attend(feats) - feats
        return nn.functional.relu(self.trans_bn(self.trans_conv(offset))) + feats
