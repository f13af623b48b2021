"""KPConv (Thomas et al., "KPConv: Flexible and Deformable Convolution for Point Clouds", ICCV 2019): the rigid
kernel-point convolution with linear influence, as PTNet-PLT's feature embedding uses it.

For a query point x with neighbours y_i (features f_i) and kernel points x~_k (fixed offsets inside a ball):

    g(x) = 1/n(x) * sum_i sum_k h(y_i - x, x~_k) W_k f_i,     h(d, x~) = max(0, 1 - |d - x~| / sigma)

n(x) is the number of neighbours that reach at least one kernel point (at least 1) when `normalize` is on
[R KPConv-PyTorch divides by the neighbour count], else 1 (the paper's plain sum). Kernel disposition [C]: one point
at the centre and the others on a shell at `ratio * radius` [R KPConv-PyTorch ratio 0.66]; 15 points (the KPConv
default) are the centre, the 6 axis directions and the 8 cube diagonals (the vertices of a rhombic dodecahedron,
a symmetric stand-in for KPConv's optimised 15-point disposition); other counts use a Fibonacci sphere.

Neighbour indices come from the caller (nn.neighbors.knn: cKDTree on the CPU for large clouds), so the same
neighbourhoods can be shared and tested. Coordinates and radii are in the caller's units (metres for PTNet-PLT).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.nn.neighbors import gather_features, index_points
from lpr_core.nn.sampling import check_positive_int

SHELL_RATIO = 0.66  # [R KPConv-PyTorch kernel_point_optimization_debug(ratio=0.66)]
SQUARED_FLOOR = 1e-12  # squared distances are floored here (1 micrometre): the influence changes by < 1e-6 / sigma


def kernel_points(count: int = 15, radius: float = 1.0, ratio: float = SHELL_RATIO) -> np.ndarray:
    """(count, 3) float64 kernel point offsets: the centre, then count - 1 points on a shell of radius ratio * radius."""
    check_positive_int(count, "kernel point count")
    if not radius > 0 or not ratio > 0:
        raise ConfigError(f"kernel points need radius > 0 and ratio > 0, got radius={radius}, ratio={ratio}")
    shell = count - 1
    if shell == 14:
        axes = np.concatenate([np.eye(3), -np.eye(3)])
        corners = np.array([[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)], dtype=np.float64) / math.sqrt(3)
        directions = np.concatenate([axes, corners])
    else:  # Fibonacci sphere: near-uniform directions for any count
        i = np.arange(shell) + 0.5
        z = 1.0 - 2.0 * i / max(shell, 1)
        angle = math.pi * (1.0 + math.sqrt(5.0)) * i
        rho = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
        directions = np.stack([rho * np.cos(angle), rho * np.sin(angle), z], axis=1)
    return np.concatenate([np.zeros((1, 3)), directions * (ratio * radius)]).astype(np.float64)


class KPConv(nn.Module):
    """Rigid KPConv with linear influence: forward(query_xyz (B, M, 3), support_xyz (B, N, 3), support_feats
    (B, C_in, N), idx (B, M, K) into the support points) -> (B, C_out, M)."""

    def __init__(self, in_channels: int, out_channels: int, radius: float, sigma: float, kernel_size: int = 15,
                 normalize: bool = True, bias: bool = False) -> None:
        super().__init__()
        check_positive_int(in_channels, "in_channels")
        check_positive_int(out_channels, "out_channels")
        if not sigma > 0:
            raise ConfigError(f"KPConv sigma (the kernel points' influence distance) must be positive, got {sigma}")
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        self.radius, self.sigma, self.normalize = radius, sigma, normalize
        self.register_buffer("kernel", torch.from_numpy(kernel_points(kernel_size, radius)).float())
        self.weight = nn.Parameter(torch.empty(kernel_size * in_channels, out_channels))  # row k*C_in + c: W_k[c]
        nn.init.kaiming_uniform_(self.weight.view(kernel_size, in_channels, out_channels), a=math.sqrt(5))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def influence(self, query_xyz: torch.Tensor, support_xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """(B, M, K, kernel_size) linear influences h(y_i - x, x~_k) = max(0, 1 - |y_i - x - x~_k| / sigma)."""
        offsets = (index_points(support_xyz, idx) - query_xyz.unsqueeze(2)).detach()  # (B, M, K, 3); no gradient
        kernel = self.kernel.to(offsets.dtype)
        # |d - x~|^2 = [d, |d|^2, 1] . [-2 x~, 1, |x~|^2]: one (B*M*K, 5) x (5, P) matmul, no (B, M, K, P, 3) block
        flat = offsets.reshape(-1, 3)
        rows = torch.cat([flat, flat.square().sum(-1, keepdim=True), torch.ones_like(flat[:, :1])], dim=1)
        cols = torch.cat([-2.0 * kernel.T, torch.ones_like(kernel.T[:1]), kernel.square().sum(-1).unsqueeze(0)])
        sq = rows @ cols
        dist = sq.clamp_(min=SQUARED_FLOOR).sqrt_()  # sqrt of exact zeros takes a slow path on x86 (~15x)
        weights = dist.mul_(-1.0 / self.sigma).add_(1.0).clamp_(min=0.0)
        return weights.view(*offsets.shape[:-1], self.kernel_size)

    def forward(self, query_xyz: torch.Tensor, support_xyz: torch.Tensor, support_feats: torch.Tensor,
                idx: torch.Tensor) -> torch.Tensor:
        B, M, _ = idx.shape
        if support_feats.dim() != 3 or support_feats.shape[1] != self.in_channels:
            raise ConfigError(f"KPConv expects support_feats (B, {self.in_channels}, N), got {tuple(support_feats.shape)}")
        if support_feats.shape[2] != support_xyz.shape[1] or query_xyz.shape[:2] != (B, M):
            raise ConfigError(f"KPConv: support_feats {tuple(support_feats.shape)}, support_xyz {tuple(support_xyz.shape)}, "
                              f"query_xyz {tuple(query_xyz.shape)} and idx {tuple(idx.shape)} do not match")
        weights = self.influence(query_xyz, support_xyz, idx).to(support_feats.dtype)  # (B, M, K, P)
        neighbours = gather_features(support_feats, idx).permute(0, 2, 3, 1)  # (B, M, K, C_in)
        weighted = weights.transpose(2, 3) @ neighbours  # (B, M, P, C_in): sum_i h_ik f_i
        out = weighted.reshape(B, M, self.kernel_size * self.in_channels) @ self.weight  # sum_k W_k (...)
        if self.normalize:
            reached = (weights.amax(-1) > 0).sum(-1, keepdim=True).clamp(min=1)  # (B, M, 1)
            out = out / reached.to(out.dtype)
        if self.bias is not None:
            out = out + self.bias
        return out.transpose(1, 2)
