"""3D-GCN graph convolution and graph max-pooling (Lin et al., CVPR 2020; reference zhihao-lin/3dgcn), as GCP-Net uses.

A kernel has a centre weight and `supports` support vectors, each with a weight and a learnable direction. For a
point i with neighbours n (K nearest, the point itself excluded):
    theta(n, s) = ReLU(cos(d_in, d_s))   d_in = unit direction from p_i to p_n, d_s = unit support direction
    out_i = W_c f_i + b_c + sum_s max_n theta(n, s) (W_s f_n + b_s)
The surface convolution (first layer, no input features) is out_i = sum_s max_n theta(n, s), one per kernel.
Graph max-pooling gives each point the channel-wise maximum over its 4 nearest neighbours (self excluded, as in
the reference) and keeps 1/rate of the points.

Which points the pooling keeps: the reference draws a random subset on every forward pass. Training does that
here too; in eval mode the pooling keeps the first N/rate points, so inference is deterministic, and the caller
orders the points so that every prefix is a fair sample independent of the order the driver wrote the points in:
`hash_order` (a pseudo-random order from a hash of the coordinates; prefixes are uniform random subsets, the
distribution training sees) or an FPS order (nn.sampling.fps_permutation).

Layout: the API is channels-first (B, C, N) like the other blocks, but the features are stored point-major
(a transposed view): the neighbour gather is then a gather of contiguous rows, and consecutive layers pass
views without copies.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.nn.neighbors import index_points, knn
from lpr_core.nn.sampling import check_positive_int

CHUNK_ELEMENTS = 1 << 17  # aligned_max's CPU chunks hold at most this many (point, neighbour, channel) products
_HASH_PRIMES = np.array([0x9E3779B185EBCA87, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


def graph_neighbors(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) indices of each point's k nearest other points, nearest first (the point itself excluded; a
    coincident duplicate still counts as a neighbour)."""
    B, N, _ = xyz.shape
    own = torch.arange(N, device=xyz.device).expand(B, N)
    return knn(xyz, xyz, k + 1, self_index=own)[..., 1:]


def neighbor_directions(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N, K, 3) unit directions from each point to its neighbours idx (B, N, K); zero for coincident points."""
    return nn.functional.normalize(index_points(xyz, idx) - xyz.unsqueeze(2), dim=-1)


def aligned_max(directions: torch.Tensor, support: torch.Tensor, idx: torch.Tensor | None = None,
                rows: torch.Tensor | None = None) -> torch.Tensor:
    """max over neighbours of theta * (neighbour's row), theta = ReLU(cos(neighbour direction, support direction)):
    directions (B, N, K, 3), support directions (3, C), rows (B, N, C) gathered at idx (B, N, K); without rows,
    max of theta alone (the surface convolution). -> (B, N, C).

    On the CPU without autograd it runs in chunks of points with in-place products, so the (chunk, K, C) block
    stays in cache and the buffers are reused (measured several times faster here than the whole (N, K, C)
    tensor at 4096 x 20 x 64)."""
    B, N, K, _ = directions.shape
    C = support.shape[1]
    unit = nn.functional.normalize(support, dim=0)
    tracked = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (directions, support, rows))
    if tracked or directions.device.type != "cpu":
        theta = torch.relu(directions @ unit)
        if rows is not None:
            theta = theta * index_points(rows, idx)
        return theta.amax(dim=2)
    out = torch.empty(B * N, C, dtype=directions.dtype, device=directions.device)
    flat_dirs = directions.reshape(B * N * K, 3)
    if rows is not None:
        flat_rows = rows.reshape(B * N, C)
        flat_idx = (idx + torch.arange(B, device=idx.device).view(B, 1, 1) * rows.shape[1]).reshape(B * N * K)
    step = max(1, min(B * N, CHUNK_ELEMENTS // (K * C)))
    theta_buf = torch.empty(step * K, C, dtype=directions.dtype, device=directions.device)  # reused: no page faults
    rows_buf = torch.empty_like(theta_buf) if rows is not None else None
    for lo in range(0, B * N, step):
        hi = min(lo + step, B * N)
        n = (hi - lo) * K
        theta = torch.mm(flat_dirs[lo * K: hi * K], unit, out=theta_buf[:n]).relu_()
        if rows is not None:
            theta.mul_(torch.index_select(flat_rows, 0, flat_idx[lo * K: hi * K], out=rows_buf[:n]))
        torch.amax(theta.view(hi - lo, K, C), dim=1, out=out[lo:hi])
    return out.view(B, N, C)


def _sum_supports(best: torch.Tensor, supports: int) -> torch.Tensor:
    """(B, N, supports * C) -> (B, N, C): the sum over supports (a plain view for one support)."""
    if supports == 1:
        return best
    B, N, SC = best.shape
    return best.view(B, N, supports, SC // supports).sum(dim=2)


def _affine(rows: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """rows (B, N, C_in) @ weight + bias (+ add), in one BLAS call (bias and addend fused into the product)."""
    B = rows.shape[0]
    base = bias if add is None else add + bias
    return torch.baddbmm(base.expand(B, rows.shape[1], -1), rows, weight.expand(B, -1, -1))


class SurfaceConv(nn.Module):
    """3D-GCN surface convolution: per kernel, the sum over supports of the best-aligned neighbour direction."""

    def __init__(self, kernels: int, supports: int = 1) -> None:
        super().__init__()
        check_positive_int(kernels, "kernels")
        check_positive_int(supports, "supports")
        self.kernels, self.supports = kernels, supports
        self.directions = nn.Parameter(torch.empty(3, supports * kernels))
        bound = 1.0 / math.sqrt(supports * kernels)
        nn.init.uniform_(self.directions, -bound, bound)

    def forward(self, directions: torch.Tensor) -> torch.Tensor:
        """Neighbour directions (B, N, K, 3) -> features (B, kernels, N)."""
        best = aligned_max(directions, self.directions)
        return _sum_supports(best, self.supports).transpose(1, 2)


class GraphConv(nn.Module):
    """3D-GCN graph convolution: centre term + sum over supports of max over neighbours (theta * support feature)."""

    def __init__(self, in_channels: int, out_channels: int, supports: int = 1) -> None:
        super().__init__()
        for value, name in ((in_channels, "in_channels"), (out_channels, "out_channels"), (supports, "supports")):
            check_positive_int(value, name)
        self.in_channels, self.out_channels, self.supports = in_channels, out_channels, supports
        # columns [0, out) are the centre weight, then one block of out columns per support (the reference layout)
        self.weight = nn.Parameter(torch.empty(in_channels, (supports + 1) * out_channels))
        self.bias = nn.Parameter(torch.empty((supports + 1) * out_channels))
        self.directions = nn.Parameter(torch.empty(3, supports * out_channels))
        bound = 1.0 / math.sqrt(out_channels * (supports + 1))
        for p in (self.weight, self.bias, self.directions):
            nn.init.uniform_(p, -bound, bound)

    def forward(self, feats: torch.Tensor, idx: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Features (B, C_in, N), neighbours idx (B, N, K) and their unit directions (B, N, K, 3) -> (B, C_out, N)."""
        if feats.shape[1] != self.in_channels:
            raise ConfigError(f"GraphConv expects {self.in_channels} input channels, got {feats.shape[1]}")
        out = self.out_channels
        rows = feats.transpose(1, 2)  # (B, N, C_in): a view of point-major storage
        support = _affine(rows, self.weight[:, out:], self.bias[out:])  # (B, N, supports * out)
        activation = _sum_supports(aligned_max(directions, self.directions, idx, support), self.supports)
        return _affine(rows, self.weight[:, :out], self.bias[:out], activation).transpose(1, 2)  # + centre term


class GraphMaxPool(nn.Module):
    """3D-GCN graph max-pooling: each kept point takes the channel-wise max over its `neighbors` nearest other
    points, and 1/rate of the points are kept: a random subset in training, the first N/rate in eval mode (the
    caller orders the points, see `hash_order`). `random_in_training=False` keeps the prefix in training too."""

    def __init__(self, rate: int = 4, neighbors: int = 4, random_in_training: bool = True) -> None:
        super().__init__()
        check_positive_int(rate, "rate")
        check_positive_int(neighbors, "neighbors")
        self.rate, self.neighbors, self.random_in_training = rate, neighbors, random_in_training

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor,
                idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Points (B, N, 3), features (B, C, N), neighbours idx (B, N, >= neighbors) nearest first, self excluded ->
        (kept points (B, M, 3), pooled features (B, C, M), kept indices (B, M)), M = max(1, N // rate)."""
        B, N, _ = xyz.shape
        if idx.shape[-1] < self.neighbors:
            raise ConfigError(f"GraphMaxPool needs {self.neighbors} neighbours per point, got {idx.shape[-1]}")
        M = max(1, N // self.rate)
        rows = feats.transpose(1, 2)  # (B, N, C)
        if self.training and self.random_in_training:
            keep = torch.rand(B, N, device=xyz.device).argsort(dim=1)[:, :M]
            kept_idx = index_points(idx[..., : self.neighbors], keep)  # (B, M, neighbors)
            kept_xyz = index_points(xyz, keep)
        else:
            keep = torch.arange(M, device=xyz.device).expand(B, M)
            kept_idx, kept_xyz = idx[:, :M, : self.neighbors], xyz[:, :M]
        pooled = index_points(rows, kept_idx).amax(dim=2)  # (B, M, C)
        return kept_xyz, pooled.transpose(1, 2), keep


def hash_order(points: np.ndarray) -> np.ndarray:
    """A permutation of the N points (int64) sorted by a hash of their float32 coordinates: pseudo-random, so
    every prefix is a uniform random subset, and fixed by the point set, not by the order the points came in
    (coincident points hash alike and are interchangeable)."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3 or arr.shape[0] == 0:
        raise ConfigError(f"points must be an (N, 3) array with N >= 1, got shape {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32) + np.float32(0.0)  # -0.0 -> 0.0
    bits = xyz.view(np.uint32).astype(np.uint64)
    with np.errstate(over="ignore"):
        h = (bits * _HASH_PRIMES).sum(axis=1, dtype=np.uint64)
        h ^= h >> np.uint64(33)  # splitmix64 / murmur3 finaliser: every input bit reaches every output bit
        h *= np.uint64(0xFF51AFD7ED558CCD)
        h ^= h >> np.uint64(33)
        h *= np.uint64(0xC4CEB9FE1A85EC53)
        h ^= h >> np.uint64(33)
    return np.argsort(h, kind="stable").astype(np.int64)
