"""Sparse voxel convolution in plain torch (FGF-Net's voxel branch; MinkowskiEngine conventions, no extension).

A batch of point clouds becomes a set of occupied voxels: integer coordinates (batch, x, y, z), one feature row each.
Every voxel coordinate is packed into one int64 key (a perfect hash: 16 bits per axis, the batch index above them)
and the voxels are kept sorted by key. A sparse convolution builds its kernel map (for each output voxel and kernel
offset, the input voxel there, if any) by looking coordinates up in a dense table of voxel rows over each batch
element's bounding box (one gather per lookup), or, where that table would be too big, by binary search among the
sorted keys (`torch.searchsorted`). It then gathers the input rows the map names and multiplies each by its offset's
weight matrix, summing over offsets; done at once, the gathered rows form a (V_out, offsets x C_in) im2col array (a
zero row where no voxel is) multiplied by the (offsets x C_in, C_out) stacked weights. CPU or CUDA.

Coordinates follow MinkowskiEngine: a tensor at stride s holds coordinates that are multiples of s; a stride-2
convolution outputs at floor(c / 2s) * 2s and gathers inputs at u + s * o for kernel offsets o in [-r, r]^3, which
equals a dense `conv3d(stride=2, padding=r)` at the occupied outputs. Kernel sizes are odd.

Cost here (one thread, 2,600 voxels of a KITTI scan, 5^3 kernel, 41k pairs): the table ~4 ms of CPU, the binary
search ~9 ms even with offsets that differ only in z sharing one search (z-neighbours have consecutive keys, so a
z-run's matches are the keys between two searches: k^2 searches instead of k^3 per voxel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from lpr_core.errors import ConfigError

AXIS_BITS = 16  # bits per axis in a voxel key; the batch index takes the bits above 3 x AXIS_BITS
AXIS_SPAN = 1 << AXIS_BITS
AXIS_OFFSET = AXIS_SPAN // 2  # coordinates are stored as c + AXIS_OFFSET, so they may be negative
MAX_COORDINATE = AXIS_OFFSET // 2  # |quantised coordinate| limit: room left for kernel offsets at coarse strides
MAX_BATCH = 1 << (63 - 3 * AXIS_BITS)
TABLE_LIMIT = 1 << 25  # kernel maps use a dense lookup table of at most this many int64 entries (256 MB), else search
KernelMapMethod = Literal["auto", "table", "search"]


@dataclass(frozen=True)
class SparseVoxels:
    """Occupied voxels of a batch: coords (V, 4) int64 (batch, x, y, z; multiples of `stride`), feats (V, C), and
    keys (V,) int64, sorted ascending with the rows in key order (so each batch element's voxels are contiguous)."""

    coords: torch.Tensor
    feats: torch.Tensor
    keys: torch.Tensor
    stride: int
    batch_size: int

    def with_feats(self, feats: torch.Tensor) -> SparseVoxels:
        """The same voxels carrying other features (V, C')."""
        if feats.shape[0] != self.coords.shape[0]:
            raise ConfigError(f"features for {self.coords.shape[0]} voxels expected, got {feats.shape[0]} rows")
        return SparseVoxels(self.coords, feats, self.keys, self.stride, self.batch_size)

    def centres(self, step: float) -> torch.Tensor:
        """(V, 3) metric centres of the voxels in point units: (c + stride / 2) * step."""
        return (self.coords[:, 1:].to(self.feats.dtype) + 0.5 * self.stride) * step

    def counts(self) -> torch.Tensor:
        """(B,) voxels per batch element."""
        return torch.bincount(self.coords[:, 0], minlength=self.batch_size)

    def padded(self, step: float, pad_xyz: float = 1e3) -> tuple[torch.Tensor, torch.Tensor]:
        """Dense per-element views for point-wise ops: centres (B, Vmax, 3) and feats (B, C, Vmax); missing rows sit
        at `pad_xyz` (far from every real point) with zero features."""
        counts = self.counts()
        vmax = int(counts.max()) if counts.numel() else 0
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(self.coords), device=self.coords.device) - starts[self.coords[:, 0]]
        xyz = self.feats.new_full((self.batch_size, vmax, 3), pad_xyz)
        feats = self.feats.new_zeros((self.batch_size, vmax, self.feats.shape[1]))
        xyz = xyz.index_put((self.coords[:, 0], slot), self.centres(step))
        feats = feats.index_put((self.coords[:, 0], slot), self.feats)
        return xyz, feats.transpose(1, 2)


def voxel_keys(coords: torch.Tensor) -> torch.Tensor:
    """One int64 key per (..., 4) coordinate (batch, x, y, z): order = batch, then x, y, z."""
    c = coords + torch.tensor([0, AXIS_OFFSET, AXIS_OFFSET, AXIS_OFFSET], device=coords.device)
    return ((c[..., 0] * AXIS_SPAN + c[..., 1]) * AXIS_SPAN + c[..., 2]) * AXIS_SPAN + c[..., 3]


def keys_to_coords(keys: torch.Tensor) -> torch.Tensor:
    """The (…, 4) coordinates (batch, x, y, z) of voxel keys."""
    z = keys % AXIS_SPAN - AXIS_OFFSET
    y = (keys // AXIS_SPAN) % AXIS_SPAN - AXIS_OFFSET
    x = (keys // (AXIS_SPAN * AXIS_SPAN)) % AXIS_SPAN - AXIS_OFFSET
    b = keys // (AXIS_SPAN ** 3)
    return torch.stack([b, x, y, z], dim=-1)


def offset_keys(offsets: torch.Tensor) -> torch.Tensor:
    """Key increments (K,) of coordinate offsets (K, 3): key(c + o) = key(c) + offset_keys(o) while axes stay in range."""
    return (offsets[:, 0] * AXIS_SPAN + offsets[:, 1]) * AXIS_SPAN + offsets[:, 2]


def voxelize(points: torch.Tensor, step: float) -> tuple[SparseVoxels, torch.Tensor]:
    """Quantise (B, N, 3) points with voxel edge `step`: the occupied voxels (feature 1 each, as MinkLoc3D) and the
    (B, N) index of each point's voxel. Voxels are sorted by key, so the result does not depend on point order."""
    if points.dim() != 3 or points.shape[-1] != 3 or points.shape[1] == 0:
        raise ConfigError(f"points must be (B, N, 3) with N >= 1, got {tuple(points.shape)}")
    if not step > 0:
        raise ConfigError(f"quantisation step must be positive, got {step!r}")
    B, N, _ = points.shape
    if B > MAX_BATCH:
        raise ConfigError(f"at most {MAX_BATCH} point clouds per voxel batch, got {B}")
    grid = torch.floor(points.detach() / step)
    if not torch.isfinite(grid).all() or float(grid.abs().max()) > MAX_COORDINATE:
        raise ConfigError(f"points quantise outside +-{MAX_COORDINATE} voxels at step {step} (or are not finite): "
                          f"scale the points (e.g. preprocessing.normalize) or use a larger step")
    batch = torch.arange(B, device=points.device).view(B, 1, 1).expand(B, N, 1)
    coords = torch.cat([batch, grid.long()], dim=-1).reshape(-1, 4)
    keys, inverse = torch.unique(voxel_keys(coords), sorted=True, return_inverse=True)
    ones = points.new_ones((len(keys), 1))
    return SparseVoxels(keys_to_coords(keys), ones, keys, 1, B), inverse.view(B, N)


def kernel_offsets(kernel_size: int, scale: int = 1, device: torch.device | None = None) -> torch.Tensor:
    """(k^3, 3) int64 offsets of an odd cubic kernel, times `scale` (the input tensor stride); x slowest, z fastest,
    matching the (kx, ky, kz) order of a dense conv3d weight."""
    check_kernel_size(kernel_size)
    r = kernel_size // 2
    span = torch.arange(-r, r + 1, device=device) * scale
    return torch.stack(torch.meshgrid(span, span, span, indexing="ij"), dim=-1).reshape(-1, 3)


def kernel_map(inputs: SparseVoxels, out_coords: torch.Tensor, out_keys: torch.Tensor, kernel_size: int,
               method: KernelMapMethod = "auto") -> torch.Tensor:
    """(V_out, k^3) int64: for each output voxel and kernel offset (kernel_offsets order), the row of the input voxel
    at the output's coordinate + inputs.stride * offset, or V_in (a zero row) where there is none. method "table":
    a dense lookup table over each batch element's bounding box, one gather per lookup ("auto" takes it while the
    table holds at most TABLE_LIMIT entries); "search": binary search among the sorted keys (any extent)."""
    check_kernel_size(kernel_size)
    if method not in ("auto", "table", "search"):
        raise ConfigError(f"kernel map method must be auto, table or search, got {method!r}")
    if method != "search" and len(inputs.keys):
        found = _table_map(inputs, out_coords, kernel_size, limit=TABLE_LIMIT if method == "auto" else None)
        if found is not None:
            return found
    return _search_map(inputs.keys, out_keys, kernel_size, inputs.stride)


def _table_map(inputs: SparseVoxels, out_coords: torch.Tensor, kernel_size: int, limit: int | None) -> torch.Tensor | None:
    """kernel_map through a dense (B, X, Y, Z) table of input rows (V_in: empty) in units of the input stride, padded
    so that every output's kernel stays inside; None when the table would exceed `limit` entries."""
    s, r = inputs.stride, kernel_size // 2
    device = inputs.keys.device
    grid_in = torch.div(inputs.coords[:, 1:], s, rounding_mode="floor")
    grid_out = torch.div(out_coords[:, 1:], s, rounding_mode="floor")  # outputs sit on coarser multiples of s
    batch_in, batch_out = inputs.coords[:, 0], out_coords[:, 0]
    low = grid_in.new_full((inputs.batch_size, 3), MAX_COORDINATE + 1)
    low = low.scatter_reduce(0, batch_in[:, None].expand(-1, 3), grid_in, reduce="amin")
    low = low.scatter_reduce(0, batch_out[:, None].expand(-1, 3), grid_out, reduce="amin")  # strided outputs floor lower
    low = low - r  # room below for the kernel
    local_in = grid_in - low[batch_in]
    local_out = grid_out - low[batch_out]
    extent = (torch.maximum(local_in.max(0).values, local_out.max(0).values) + r + 1).tolist()
    size = inputs.batch_size * extent[0] * extent[1] * extent[2]
    if limit is not None and size > limit:
        return None
    strides = torch.tensor([extent[1] * extent[2], extent[2], 1], device=device)
    n_in = len(grid_in)
    table = torch.full((size,), n_in, dtype=torch.long, device=device)
    table[batch_in * (extent[0] * strides[0]) + local_in @ strides] = torch.arange(n_in, device=device)
    deltas = kernel_offsets(kernel_size, 1, device) @ strides  # (k^3,) linear steps of the offsets
    return table[(batch_out * (extent[0] * strides[0]) + local_out @ strides)[:, None] + deltas[None]]


def _search_map(in_keys: torch.Tensor, out_keys: torch.Tensor, kernel_size: int, scale: int) -> torch.Tensor:
    """kernel_map by binary search among the sorted input keys. Offsets that differ only in z share one z-run
    [first, first + 2r * scale] of consecutive keys, found by two searches; the members of every non-empty run are
    then enumerated."""
    k, r = kernel_size, kernel_size // 2
    device = in_keys.device
    xy = kernel_offsets(k, scale, device).view(k * k, k, 3)[:, 0]  # dz = -r * scale: the lowest member of each run
    first = (out_keys[:, None] + offset_keys(xy)[None]).reshape(-1)  # (V_out * k^2,)
    lo = torch.searchsorted(in_keys, first)
    hi = torch.searchsorted(in_keys, first + 2 * r * scale, right=True)
    count = hi - lo
    runs = torch.nonzero(count).squeeze(1)  # (output voxel, xy offset) pairs with any input voxel in their z-run
    count, lo = count[runs], lo[runs]
    run_of = torch.repeat_interleave(torch.arange(len(runs), device=device), count)
    rank = torch.arange(len(run_of), device=device) - (torch.cumsum(count, 0) - count)[run_of]  # position in the run
    inputs = lo[run_of] + rank
    run = runs[run_of]
    dz = torch.div(in_keys[inputs] - first[run], scale, rounding_mode="floor")  # 0 .. 2r
    table = torch.full((len(out_keys), k ** 3), len(in_keys), dtype=torch.long, device=device)
    table[run // (k * k), (run % (k * k)) * k + dz] = inputs
    return table


def downsample(voxels: SparseVoxels, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Output coordinates and sorted keys of a stride-`factor` convolution: floor(c / s') * s', s' = stride * factor."""
    s = voxels.stride * factor
    coords = voxels.coords.clone()
    coords[:, 1:] = torch.div(coords[:, 1:], s, rounding_mode="floor") * s
    keys = torch.unique(voxel_keys(coords), sorted=True)
    return keys_to_coords(keys), keys


class SparseConv3d(nn.Module):
    """Sparse 3D convolution (odd cubic kernel, stride 1 or 2^n) on SparseVoxels, bias-free like MinkLoc's convs.
    weight[o] (C_in, C_out) is the matrix of kernel offset o (kernel_offsets order)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, bias: bool = False,
                 kernel_map_method: KernelMapMethod = "auto") -> None:
        super().__init__()
        check_kernel_size(kernel_size)
        self.kernel_map_method = kernel_map_method
        if stride < 1 or stride & (stride - 1):
            raise ConfigError(f"sparse conv stride must be a power of two, got {stride}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.weight = nn.Parameter(torch.empty(kernel_size ** 3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        bound = 1.0 / math.sqrt(in_channels * kernel_size ** 3)  # torch's Conv3d default (kaiming_uniform, a=sqrt(5))
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        if x.feats.shape[1] != self.in_channels:
            raise ConfigError(f"sparse conv expects {self.in_channels} input channels, got {x.feats.shape[1]}")
        if self.stride == 1:
            coords, keys = x.coords, x.keys
        else:
            coords, keys = downsample(x, self.stride)
        rows = kernel_map(x, coords, keys, self.kernel_size, self.kernel_map_method)
        padded = torch.cat([x.feats, x.feats.new_zeros((1, self.in_channels))])  # row V_in: no voxel there
        columns = padded[rows].view(len(keys), -1)  # im2col (V_out, k^3 x C_in)
        out = columns @ self.weight.view(-1, self.out_channels)  # = sum over offsets o of x_o W_o
        if self.bias is not None:
            out = out + self.bias
        return SparseVoxels(coords, out, keys, x.stride * self.stride, x.batch_size)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}"


class SparseConvBlock(nn.Module):
    """SparseConv3d + BatchNorm + ReLU over the voxels (MinkLoc3D / PTC-Net's BasicSpconvBlock)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.conv = SparseConv3d(in_channels, out_channels, kernel_size, stride)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        y = self.conv(x)
        return y.with_feats(torch.relu(self.bn(y.feats)))


def check_kernel_size(kernel_size: int) -> None:
    """Refuse even or non-positive kernel sizes (a sparse kernel is centred on its voxel)."""
    if int(kernel_size) != kernel_size or kernel_size < 1 or kernel_size % 2 == 0:
        raise ConfigError(f"sparse conv kernel size must be a positive odd integer, got {kernel_size!r}")
