"""DGCNN's EdgeConv (Wang et al., "Dynamic Graph CNN", TOG 2019), the graph convolution of FGF-Net's point branch.

For query point i with neighbours j (indices (B, M, K), e.g. a kNN graph with the point itself first):
    h_i = max_j LeakyReLU(BN(W [x_i ; x_j - x_i]))
W is a 1x1 Conv2d over the 2C edge channels, as in DGCNN. Since W [x_i ; x_j - x_i] = (W_c - W_n) x_i + W_n x_j,
the convolution runs on the N points before gathering rather than on the M x K edges (the same numbers, K times
fewer multiply-adds), and the gathered neighbourhood is (B, K, M, C): whole feature rows are copied and the max
over K runs over contiguous slabs. In eval mode
BatchNorm is a per-channel affine map and LeakyReLU is increasing, so the max over j moves inside: channels with a
positive BN scale take max_j, the others min_j of W_n x_j, and the activation runs on (M, C) instead of (K, M, C);
the neighbours are then gathered a chunk of queries at a time (CHUNK_VALUES), so the working set stays in cache.
"""

from __future__ import annotations

import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.nn.neighbors import index_points

CHUNK_VALUES = 1 << 18  # eval: gather at most this many neighbour values at a time (1 MB: stays in cache, no page faults)


class EdgeConv(nn.Module):
    """EdgeConv: (B, C_in, N) features and (B, M, K) neighbour indices of the first M points -> (B, C_out, M)."""

    def __init__(self, in_channels: int, out_channels: int, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.conv = nn.Conv2d(2 * in_channels, out_channels, kernel_size=1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.negative_slope = negative_slope

    def forward(self, feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        if feats.dim() != 3 or feats.shape[1] != self.in_channels:
            raise ConfigError(f"EdgeConv expects (B, {self.in_channels}, N) features, got {tuple(feats.shape)}")
        M, N = idx.shape[1], feats.shape[2]
        if N < M:
            raise ConfigError(f"EdgeConv queries are the first M of the N points: M={M} > N={N}")
        w = self.conv.weight.view(self.out_channels, 2 * self.in_channels)
        w_centre, w_neighbour = w[:, : self.in_channels], w[:, self.in_channels :]
        rows = feats.transpose(1, 2)  # (B, N, C_in)
        centre = rows[:, :M] @ (w_centre - w_neighbour).T  # (B, M, C_out)
        projected = rows @ w_neighbour.T  # (B, N, C_out)
        bn = self.bn
        if self.training or not bn.track_running_stats or bn.running_var is None:
            neighbour = index_points(projected, idx.transpose(1, 2))  # (B, K, M, C_out): K-major, whole rows
            edges = bn((centre.unsqueeze(1) + neighbour).permute(0, 3, 2, 1))  # (B, C_out, M, K)
            return nn.functional.leaky_relu(edges, self.negative_slope).amax(dim=-1)
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # eval BN: scale * x + shift
        shift = bn.bias - scale * bn.running_mean
        positive = scale >= 0
        every_positive = bool(positive.all())
        step = max(1, CHUNK_VALUES // max(1, idx.shape[0] * idx.shape[2] * self.out_channels))
        parts = []
        for lo in range(0, M, step):
            neighbour = index_points(projected, idx[:, lo : lo + step].transpose(1, 2))  # (B, K, m, C_out)
            if every_positive:  # the usual case: one reduction
                parts.append(neighbour.amax(dim=1))
            else:
                parts.append(torch.where(positive, neighbour.amax(dim=1), neighbour.amin(dim=1)))
        extreme = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        y = nn.functional.leaky_relu(scale * (centre + extreme) + shift, self.negative_slope)
        return y.transpose(1, 2)
