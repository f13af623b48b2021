"""PTNet-PLT (point transformer network with pyramid learnable tokens, "Pyramid Learnable Tokens for 3D LiDAR Place
Recognition"), from the paper; no public code. Raw scans, metric coordinates (preprocessing: 20,000 random points
in an 80 m crop, no ground removal, normalize false).

    to_tensors (numpy, once per scan; deterministic and independent of the input point order):
        canonical order (lexsort of x, y, z, I); per-point input [x, y, z, r, theta, phi, I] [P eq. 1], scaled to
        about [-1, 1]: x, y, z, r / coordinate_scale_m, theta / pi, phi / (pi / 2), I / intensity full scale
        stage-1 points: all N, or stage_points[0] of them chosen by a voxel grid (one point per stage1_voxel_m
            voxel, then a seeded random pick / top-up) [C: FPS 20000 -> 4096 costs ~0.14 s here]
        stage-2 points: FPS of the stage-1 points (or of a seeded random subset of fps_candidates of them) [P FPS];
            its FPS order makes stages 3 and 4 prefixes of it [R PTC-Net prefixes of one FPS order]
        points (B, N, 3) metric, reordered so that each stage is a prefix; features (B, 7, N) in the same order
    network:
        embedding: KPConv (15 kernel points, linear influence, rigid) from the k nearest of all N input points
            onto the stage-1 points, BN, LeakyReLU 0.1 [P/R KPConv]                  -> (B, C1, M1)
        stage 1: shifted cube attention (regular cubes, then cubes shifted by half) -> T1 learnable tokens
        stage s = 2..4: down-sampling [P FPS + kNN + max-pool]: per stage-s point, the max over its k nearest
            stage-(s-1) points' features, then Linear + BN + ReLU to the stage width [C]
            -> shifted cube attention -> T_s tokens (token cross-attention, Gumbel-softmax hard assignment)
        descriptor: per stage, LayerNorm of its tokens, flatten (T_s * C_s), Linear -> stage_dims[s]; concat
            (256-d) [P project to one width and concatenate], L2-normalised (L2 distance in [0, 2]) [C]
    CPU default (config/ptnet_plt.yaml): 20000 input points; stage 1: 4096 points x 32 channels, 4 m cubes, 8 tokens;
    stage 2: 1024 x 64, 12 m, 4 tokens; stage 3: 256 x 128, 24 m, 2; stage 4: 64 x 256, 48 m, 1; each stage's
    tokens flatten to 256 values -> 64; 2.22M parameters. config/ptnet_plt_paper.yaml: stages 20000/4096/1024/256.

Intensity [C]: drivers publish it on different scales (KITTI float 0-1, Velodyne/Hesai/Livox 0-255, Ouster 16-bit
0-65535). `intensity_scale` > 0 divides by that value; 0 (auto) detects the full scale per scan: the smallest of
1, 255 and 65535 that is at least the scan's 99.9th intensity percentile (one stray value cannot flip it). The
result is clipped to [0, 1]; a scan without intensity (or NaN values) reads 0. On the real scans: KITTI 1, VLP-16,
NCLT HDL-32, Livox, MulRan Riverside 255; MulRan KAIST03's floats (3-20) also read as 0-255. A 16-bit sensor whose
scans stay below 256 (dark scenes) would be taken for 8-bit: set intensity_scale: 65535 for it.

Training (not here; the training issue): triplet margin loss L = sum max(D(a, p) - D(a, n) + M, 0) with Euclidean
D [P eq. 2]; the margin M is not given: 0.2 [C]. The paper gives no batch size, learning rate, epochs, mining or
augmentation.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.models.base import ModelParams
from lpr_core.models.torch_model import TorchDescriptorModel
from lpr_core.nn.cube_attention import ShiftedCubeAttention, TokenCrossAttention
from lpr_core.nn.kpconv import KPConv
from lpr_core.nn.neighbors import index_points, knn
from lpr_core.nn.sampling import fps_order
from lpr_core.preprocess import PreparedScan

INPUT_FEATURES = 7  # [x, y, z, r, theta, phi, I]
FULL_SCALES = (1.0, 255.0, 65535.0)  # float drivers, 8-bit drivers, 16-bit drivers
AUTO_QUANTILE = 99.9  # percentile the automatic full-scale rule looks at
NORM_EPS = 1e-12


@dataclass(frozen=True)
class PTNetPLTParams(ModelParams):
    input_points: int = 20000  # [P raw scans of 20k+ points; C fixed size, random subsample / pad]
    descriptor_dim: int = 256  # [C] sum of stage_dims
    stage_points: list[int] = field(default_factory=lambda: [4096, 1024, 256, 64])  # [C] stage points (paper file 20000/...)
    widths: list[int] = field(default_factory=lambda: [32, 64, 128, 256])  # [C] feature width of each stage
    heads: list[int] = field(default_factory=lambda: [1, 2, 4, 8])  # [C] self-attention heads per stage (32 channels a head)
    tokens: list[int] = field(default_factory=lambda: [8, 4, 2, 1])  # [P decreasing to 1 in the last stage; C the counts]
    cube_sizes: list[float] = field(default_factory=lambda: [4.0, 12.0, 24.0, 48.0])  # [C] cube edge per stage, metres
    max_cube_points: list[int] = field(default_factory=lambda: [64, 64, 64, 64])  # [C] denser cubes split (0: never)
    shifted: bool = True  # [P] second block on cubes shifted by half a cube (false: the paper's "w/o shift" ablation)
    position_encoding: bool = True  # [C] learned encoding of each point's offset from its cube centre
    ffn_ratio: int = 2  # [C] FFN hidden width / width, self- and cross-attention
    embed_neighbors: int = 16  # [C] k nearest input points of each stage-1 point (KPConv neighbourhood)
    kernel_points: int = 15  # [P/R KPConv] rigid kernel, linear influence
    kernel_radius_m: float = 1.5  # [C] kernel radius (shell at 0.66 of it [R KPConv])
    kernel_sigma_m: float = 1.0  # [C] influence distance of each kernel point
    kpconv_normalize: bool = True  # [R KPConv-PyTorch] divide by the neighbours that reach the kernel
    down_neighbors: int = 16  # [C] k of the down-sampling kNN + max-pool
    gumbel_tau: float = 1.0  # [R GroupViT] Gumbel-softmax temperature
    stage_dims: list[int] = field(default_factory=lambda: [64, 64, 64, 64])  # [C] each stage's tokens projected to this width
    stage1_voxel_m: float = 0.5  # [C] voxel grid choosing the stage-1 points when stage_points[0] < input_points
    fps_candidates: int = 2048  # [C] FPS for stage 2 over a seeded random subset this size (0: all stage-1 points)
    sampling_seed: int = 0  # [C] seed of the random picks in to_tensors (fixed: the same scan, the same points)
    intensity_scale: float = 0.0  # [C] intensity full scale (1, 255, 65535, ...); 0: auto, detected per scan
    coordinate_scale_m: float = 80.0  # [C] x, y, z, r are divided by this (the crop range) in the input features
    normalize_descriptor: bool = True  # [C] L2-normalised descriptors

    def __post_init__(self) -> None:
        def fail(text: str) -> None:
            raise ConfigError(f"ptnet_plt: {text}")

        stages = len(self.stage_points)
        if stages < 1:
            fail("stage_points must name at least one stage")
        for name in ("widths", "heads", "tokens", "cube_sizes", "max_cube_points", "stage_dims"):
            if len(getattr(self, name)) != stages:
                fail(f"{name} needs one value per stage ({stages}), got {getattr(self, name)}")
        sizes = (self.input_points, *self.stage_points)
        if any(b < 1 or b > a for a, b in itertools.pairwise(sizes)):
            fail(f"stage_points must be positive and non-increasing from input_points ({self.input_points}), "
                 f"got {self.stage_points}")
        counts = (*self.widths, *self.heads, *self.tokens, *self.stage_dims, self.ffn_ratio, self.embed_neighbors,
                  self.kernel_points, self.down_neighbors)
        if any(c < 1 for c in counts):
            fail("widths, heads, tokens, stage_dims, ffn_ratio, neighbour counts and kernel_points must be >= 1")
        if any(w % h for w, h in zip(self.widths, self.heads, strict=True)):
            fail(f"heads {self.heads} must divide widths {self.widths}")
        if sum(self.stage_dims) != self.descriptor_dim:
            fail(f"stage_dims {self.stage_dims} must add up to descriptor_dim ({self.descriptor_dim})")
        if any(not c > 0 for c in self.cube_sizes) or any(m < 0 for m in self.max_cube_points):
            fail("cube_sizes must be positive and max_cube_points >= 0")
        positive = ("kernel_radius_m", "kernel_sigma_m", "gumbel_tau", "stage1_voxel_m", "coordinate_scale_m")
        for name in positive:
            if not getattr(self, name) > 0:
                fail(f"{name} must be positive, got {getattr(self, name)}")
        if self.intensity_scale < 0 or self.fps_candidates < 0:
            fail("intensity_scale (0: auto) and fps_candidates (0: all) must be >= 0")
        if stages > 1 and 0 < self.fps_candidates < self.stage_points[1]:
            fail(f"fps_candidates ({self.fps_candidates}) must be 0 or at least stage_points[1] ({self.stage_points[1]})")


def intensity_full_scale(intensity: np.ndarray) -> float:
    """The full scale of a scan's intensities: the smallest of 1, 255, 65535 that is >= their 99.9th percentile."""
    finite = intensity[np.isfinite(intensity)]
    if finite.size == 0:
        return 1.0
    level = float(np.percentile(finite, AUTO_QUANTILE))
    return next((s for s in FULL_SCALES if level <= s), FULL_SCALES[-1])


def normalize_intensity(intensity: np.ndarray | None, count: int, scale: float = 0.0) -> np.ndarray:
    """Intensities in [0, 1] (float32, (count,)): divided by `scale`, or by the detected full scale when scale is 0;
    missing or non-finite values read 0."""
    if intensity is None:
        return np.zeros(count, dtype=np.float32)
    values = np.asarray(intensity, dtype=np.float32).reshape(-1)
    if len(values) != count:
        raise ConfigError(f"ptnet_plt: {len(values)} intensities for {count} points")
    full = scale if scale > 0 else intensity_full_scale(values)
    out = np.clip(values / np.float32(full), 0.0, 1.0)
    return np.where(np.isfinite(values), out, np.float32(0.0)).astype(np.float32, copy=False)


def point_features(points: np.ndarray, intensity: np.ndarray, coordinate_scale: float) -> np.ndarray:
    """(N, 7) float32 [x, y, z, r, theta, phi, I] [P eq. 1] with x, y, z, r / coordinate_scale, theta (azimuth,
    atan2(y, x)) / pi, phi (elevation, atan2(z, horizontal range)) / (pi / 2), I as given (already in [0, 1])."""
    xyz = np.asarray(points, dtype=np.float32)
    horizontal = np.hypot(xyz[:, 0], xyz[:, 1])
    r = np.sqrt(horizontal * horizontal + xyz[:, 2] * xyz[:, 2])
    theta = np.arctan2(xyz[:, 1], xyz[:, 0])
    phi = np.arctan2(xyz[:, 2], horizontal)
    out = np.empty((len(xyz), INPUT_FEATURES), dtype=np.float32)
    out[:, :3] = xyz / coordinate_scale
    out[:, 3] = r / coordinate_scale
    out[:, 4] = theta / math.pi
    out[:, 5] = phi / (math.pi / 2)
    out[:, 6] = intensity
    return out


def canonical_order(points: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """A permutation sorting the points by x, then y, z and intensity: inputs that differ only in point order
    become the same arrays, so everything after it (random picks included) depends on the geometry alone."""
    xyz = np.asarray(points)
    order = np.argsort(xyz[:, 0], kind="stable")  # by x, then only the few runs of equal x lexsorted (3x faster)
    x = xyz[order, 0]
    tie = x[1:] == x[:-1]
    if tie.any():
        in_run = np.zeros(len(x), dtype=bool)
        in_run[1:] |= tie
        in_run[:-1] |= tie
        where = np.flatnonzero(in_run)  # the runs are contiguous and in x order: sorting them in place is the lexsort
        tied = order[where]
        order[where] = tied[np.lexsort((intensity[tied], xyz[tied, 2], xyz[tied, 1], xyz[tied, 0]))]
    return order


def voxel_pick(points: np.ndarray, count: int, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of `count` points: one per occupied voxel (its first point in array order), a random `count` of those
    when there are more voxels, else all of them topped up with random other points (repeats only if N < count)."""
    n = len(points)
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, first = np.unique(keys, return_index=True)
    if len(first) >= count:
        return np.sort(rng.choice(first, count, replace=False))
    rest = np.ones(n, dtype=bool)
    rest[first] = False
    others = np.flatnonzero(rest)
    need = count - len(first)
    extra = rng.choice(others, min(need, len(others)), replace=False)
    chosen = np.sort(np.concatenate([first, extra]))
    return np.resize(chosen, count) if len(chosen) < count else chosen


def stage_permutation(points: np.ndarray, p: PTNetPLTParams) -> np.ndarray:
    """A permutation of the N (canonically ordered) points: stage 2 in FPS order first (stages 3, 4 are its
    prefixes), then the other stage-1 points, then the other input points, each in array order."""
    n = len(points)
    rng = np.random.default_rng(p.sampling_seed)
    m1 = p.stage_points[0]
    stage1 = np.arange(n) if m1 >= n else voxel_pick(points, m1, p.stage1_voxel_m, rng)
    if len(p.stage_points) == 1:
        head = stage1
    else:
        m2 = p.stage_points[1]
        candidates = stage1
        if 0 < p.fps_candidates < len(stage1):
            candidates = np.sort(rng.choice(stage1, p.fps_candidates, replace=False))
        head = candidates[fps_order(points[candidates], m2)]
    taken = np.zeros(n, dtype=bool)
    taken[head] = True
    in_stage1 = np.zeros(n, dtype=bool)
    in_stage1[stage1] = True
    return np.concatenate([head, np.flatnonzero(in_stage1 & ~taken), np.flatnonzero(~in_stage1 & ~taken)])


class DownSample(nn.Module):
    """FPS + kNN + max-pool [P]: forward(query_xyz (B, M, 3) = the first M support points, support_xyz (B, N, 3),
    feats (B, C_in, N)) -> (B, C_out, M): each query point's k nearest support points' features, max-pooled
    [P: "group the features ... max pooling"], then Linear + BN + ReLU to the next stage's width [C]."""

    def __init__(self, in_channels: int, out_channels: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(self, query_xyz: torch.Tensor, support_xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        B, M, _ = query_xyz.shape
        idx = knn(query_xyz, support_xyz, self.k, self_index=torch.arange(M, device=query_xyz.device).expand(B, M))
        pooled = index_points(feats.transpose(1, 2), idx).amax(2)  # (B, M, C_in)
        return torch.relu(self.bn(self.linear(pooled).transpose(1, 2)))


class PTNetPLTNetwork(nn.Module):
    """forward(points (B, N, 3) metric, stage prefixes first; features (B, 7, N)) -> (B, descriptor_dim)."""

    def __init__(self, p: PTNetPLTParams) -> None:
        super().__init__()
        self.p = p
        self.embed = KPConv(INPUT_FEATURES, p.widths[0], p.kernel_radius_m, p.kernel_sigma_m, p.kernel_points,
                            normalize=p.kpconv_normalize)
        self.embed_bn = nn.BatchNorm1d(p.widths[0])
        self.downs = nn.ModuleList(
            DownSample(p.widths[s - 1], p.widths[s], p.down_neighbors) for s in range(1, len(p.widths)))
        self.attentions = nn.ModuleList(
            ShiftedCubeAttention(w, h, c, p.ffn_ratio, m, p.shifted, p.position_encoding)
            for w, h, c, m in zip(p.widths, p.heads, p.cube_sizes, p.max_cube_points, strict=True))
        self.cross = nn.ModuleList(
            TokenCrossAttention(w, t, p.gumbel_tau, p.ffn_ratio) for w, t in zip(p.widths, p.tokens, strict=True))
        self.token_norms = nn.ModuleList(nn.LayerNorm(w) for w in p.widths)
        self.heads = nn.ModuleList(nn.Linear(w * t, d) for w, t, d in zip(p.widths, p.tokens, p.stage_dims, strict=True))

    def forward(self, points: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        B, N, _ = points.shape
        if features.shape != (B, INPUT_FEATURES, N):
            raise ConfigError(f"ptnet_plt expects features (B, {INPUT_FEATURES}, N) for points {tuple(points.shape)}, "
                              f"got {tuple(features.shape)}")
        m1 = self.p.stage_points[0]
        xyz = points[:, :m1]
        idx = knn(xyz, points, self.p.embed_neighbors, self_index=torch.arange(m1, device=points.device).expand(B, m1))
        x = nn.functional.leaky_relu(self.embed_bn(self.embed(xyz, points, features, idx)), 0.1)
        parts = []
        for s, (attention, cross) in enumerate(zip(self.attentions, self.cross, strict=True)):
            if s > 0:
                query = points[:, : self.p.stage_points[s]]
                x = self.downs[s - 1](query, xyz, x)
                xyz = query
            x = attention(xyz, x)
            tokens = self.token_norms[s](cross(x))  # (B, T, C)
            parts.append(self.heads[s](tokens.flatten(1)))
        descriptor = torch.cat(parts, dim=1)
        if self.p.normalize_descriptor:
            descriptor = nn.functional.normalize(descriptor, dim=1, eps=NORM_EPS)
        return descriptor


class PTNetPLT(TorchDescriptorModel):
    """PTNet-PLT: raw 20,000-point scans with [x, y, z, r, theta, phi, I] -> 256-d L2-normalised descriptor."""

    name = "ptnet_plt"
    Params = PTNetPLTParams
    params: PTNetPLTParams
    normalized_input = False  # metric points: cubes, kernel radii and the spherical inputs are in metres

    def build_network(self) -> nn.Module:
        return PTNetPLTNetwork(self.params)

    @property
    def descriptor_dim(self) -> int:
        return self.params.descriptor_dim

    def to_tensors(self, batch: Sequence[PreparedScan]) -> dict[str, torch.Tensor]:
        """`points` (B, N, 3) metric, each scan canonically ordered then permuted so that every stage is a prefix;
        `features` (B, 7, N): [x, y, z, r, theta, phi, I] scaled (see the module docstring)."""
        if not batch:
            raise ConfigError("ptnet_plt: an empty batch has no descriptors")
        sizes = {len(s.points) for s in batch}
        if sizes != {self.params.input_points}:
            raise ConfigError(f"ptnet_plt needs scans of {self.params.input_points} points each (preprocessing "
                              f"sampling random, num_points {self.params.input_points}), got sizes {sorted(sizes)}")
        points, features = [], []
        for scan in batch:
            xyz = np.asarray(scan.points, dtype=np.float32)
            intensity = normalize_intensity(scan.intensity, len(xyz), self.params.intensity_scale)
            order = canonical_order(xyz, intensity)
            xyz, intensity = xyz[order], intensity[order]
            perm = stage_permutation(xyz, self.params)
            xyz, intensity = xyz[perm], intensity[perm]
            points.append(xyz)
            features.append(point_features(xyz, intensity, self.params.coordinate_scale_m).T)
        return {"points": torch.from_numpy(np.stack(points)),
                "features": torch.from_numpy(np.ascontiguousarray(np.stack(features)))}
