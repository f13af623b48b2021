"""FGF-Net (Chen, Xia, Song: "FGF-Net: Frequency-Guided Fusion for Hybrid Voxel-Point LiDAR-Based Place
Recognition"), from the paper; no public code. Built as the paper and HVP-Net/PTC-Net (same authors) describe it:

    points (B, 4096, 3), normalised, in one FPS order (network_scan: FPS once per scan on the CPU)
    voxel branch: quantise (step 0.01) -> sparse conv 1->16 (k5) -> 16->32 (k3, s2) -> 32->64 (k3, s2)
    stage s (1024 then 256 points: prefixes of the FPS order), with a kNN graph (K=32, the point itself first):
        F_p = Conv1d(EdgeConv(features of the previous stage, or xyz))      point branch (DGCNN)
        F_v = FTU(voxel level of the stage): 3-NN interpolation of the voxel features at the points, 1x1 conv,
              LayerNorm, GELU                                                 (PTC-Net's feature transformation unit)
        fused = FGFM(F_p, F_v) (eq. 1-9), or F_p + F_v for ablation "A" (fusion: sum)
        out_s = LN(x + FFN(x)) with x = LN(fused + EfficientAttention(fused))
    stage 2 upsampled onto stage 1 (3-NN), concatenated, MLP to 256 (Conv1d + BN + ReLU), GeM (p learnable, 3)
    -> 256-d descriptor, L2-normalised (L2 distances in [0, 2]).

FGFM per point n (eq. 1-9): Z = DCT-II along the K neighbours of F_p (self first, nearest first); Z_L the first
16 coefficients, Z_H the other 16; E_H, E_L the mean |Z| over channels and band (a scalar per point);
G_h = sigmoid(phi_h([F_v; E_H])), F_p^H = F_p + Agg(G_h * Z_H); G_l = sigmoid(phi_l([F_v; E_L])),
F_v^L = F_v + Agg(G_l * Z_L); fused = F_p^H + F_v^L. phi is one 1x1 conv (C+1 -> C) and the gate is one value per
channel and point, shared along the band [C], so Agg(G * Z) = G * Agg(Z); Agg is the mean over the band [C].

Parameters: 212,145 at the defaults (paper: 0.22M). Tags as in models.md: [P] paper, [R] reference code, [C] choice.

Cost on this 2-core CPU (KITTI 00/000000, batch 1, one thread, CPU time while other jobs loaded the machine):
preprocessing ~65 ms, FPS 4096 -> 1024 ~10 ms, network ~50 ms: voxel branch 12 (mostly the 5^3 conv's kernel map),
stage 1 30 (kNN 7, EdgeConv 6, FGFM 11, FTU 4, transformer 2), stage 2 14 (per-op overheads at 256 points),
upsampling, head and GeM 5. Neighbourhood tensors are worked a cache-sized chunk of points at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.models.base import ModelParams
from lpr_core.models.torch_model import TorchDescriptorModel
from lpr_core.nn.attention import EfficientAttention
from lpr_core.nn.dct import dct_matrix
from lpr_core.nn.edgeconv import EdgeConv
from lpr_core.nn.mlp import SharedMLP
from lpr_core.nn.neighbors import index_points, knn
from lpr_core.nn.pooling import GeM
from lpr_core.nn.propagation import three_nn_interpolate
from lpr_core.nn.sampling import fps_reorder
from lpr_core.nn.sparse_conv import MAX_COORDINATE, SparseConvBlock, SparseVoxels, voxelize
from lpr_core.preprocess import PreparedScan, PreprocessConfig

Fusion = Literal["fgfm", "sum"]
CHUNK_VALUES = 1 << 18  # the FGFM transforms at most this many neighbourhood values at a time (1 MB: stays in cache)
MIN_CHUNK_POINTS = 64  # ... but never fewer points per step than this (large training batches)
BandAggregation = Literal["mean", "sum"]


@dataclass(frozen=True)
class FGFNetParams(ModelParams):
    input_points: int = 4096  # [P] points per scan (PointNetVLAD protocol)
    descriptor_dim: int = 256  # [P]
    quantization_step: float = 0.01  # [P] voxel edge, in normalised units
    voxel_channels: list[int] = field(default_factory=lambda: [16, 32, 64])  # [C] sparse conv widths (~0.22M in all)
    voxel_kernels: list[int] = field(default_factory=lambda: [5, 3, 3])  # [C, R MinkLoc3D/PTC-Net: conv0 kernel 5]
    voxel_strides: list[int] = field(default_factory=lambda: [1, 2, 2])  # [C]
    stage_points: list[int] = field(default_factory=lambda: [1024, 256])  # [P 1024, R PTC-Net 256]: prefixes of one FPS order
    stage_voxel_levels: list[int] = field(default_factory=lambda: [1, 2])  # [C] sparse conv (0-based) each stage's FTU reads
    stage_channels: list[int] = field(default_factory=lambda: [64, 64])  # [C] point-branch width of each stage
    k_neighbors: int = 32  # [P] kNN graph of both stages (EdgeConv and the FGFM's local DCT)
    edge_negative_slope: float = 0.2  # [R DGCNN] LeakyReLU of EdgeConv
    fusion: Fusion = "fgfm"  # [P] fgfm (eq. 1-9) or sum: ablation "A" (element-wise F_p + F_v)
    low_frequency_bands: int = 16  # [P] |L| DCT coefficients in the low band; |H| = k_neighbors - |L| (16)
    band_aggregation: BandAggregation = "mean"  # [C] Agg of eq. 6 and 8 along the band
    interpolation_k: int = 3  # [R PTC-Net FTU] nearest voxel centres interpolated onto each point
    attention_heads: int = 4  # [C] heads of the efficient attention
    ffn_ratio: int = 2  # [C] hidden width of the transformer FFN / stage width
    head_hidden: list[int] = field(default_factory=list)  # [C] hidden widths of the final MLP; []: one layer to 256
    gem_p: float = 3.0  # [P/R MinkLoc3D] GeM exponent at init
    learn_gem_p: bool = True  # [R MinkLoc3D]
    normalize_descriptor: bool = True  # [C] L2-normalise the descriptor (L2 distance in [0, 2])

    def __post_init__(self) -> None:
        def fail(text: str) -> None:
            raise ConfigError(f"fgf_net: {text}")

        positive = ("input_points", "descriptor_dim", "k_neighbors", "low_frequency_bands", "interpolation_k",
                    "attention_heads", "ffn_ratio")
        for name in positive:
            if getattr(self, name) < 1:
                fail(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.quantization_step > 0:
            fail(f"quantization_step must be positive, got {self.quantization_step}")
        if not (len(self.voxel_channels) == len(self.voxel_kernels) == len(self.voxel_strides) >= 1):
            fail("voxel_channels, voxel_kernels and voxel_strides must have the same length (one per sparse conv)")
        if not (len(self.stage_points) == len(self.stage_voxel_levels) == len(self.stage_channels) >= 1):
            fail("stage_points, stage_voxel_levels and stage_channels must have the same length (one per stage)")
        if any(k < 1 or k % 2 == 0 for k in self.voxel_kernels):
            fail(f"voxel_kernels must be positive odd sizes (a sparse kernel is centred on its voxel), got {self.voxel_kernels}")
        if any(s < 1 or s & (s - 1) for s in self.voxel_strides):
            fail(f"voxel_strides must be powers of two, got {self.voxel_strides}")
        if any(c < 1 for c in (*self.voxel_channels, *self.stage_channels, *self.head_hidden)):
            fail("channel counts must be >= 1")
        if list(self.stage_points) != sorted(self.stage_points, reverse=True) or self.stage_points[-1] < 1:
            fail(f"stage_points must be positive and non-increasing (prefixes of one FPS order), got {self.stage_points}")
        if self.stage_points[0] > self.input_points:
            fail(f"stage_points[0] ({self.stage_points[0]}) cannot exceed input_points ({self.input_points})")
        if any(not 0 <= level < len(self.voxel_channels) for level in self.stage_voxel_levels):
            fail(f"stage_voxel_levels must index the {len(self.voxel_channels)} sparse convs, got {self.stage_voxel_levels}")
        if self.fusion == "fgfm" and self.low_frequency_bands >= self.k_neighbors:
            fail(f"low_frequency_bands ({self.low_frequency_bands}) must leave high bands among k_neighbors "
                 f"({self.k_neighbors})")
        if any(c % self.attention_heads for c in self.stage_channels):
            fail(f"attention_heads ({self.attention_heads}) must divide every stage width {self.stage_channels}")
        if not self.gem_p > 0:
            fail(f"gem_p must be positive, got {self.gem_p}")


class FeatureTransformUnit(nn.Module):
    """PTC-Net's FTU: voxel features at the points, (B, C_voxel) -> (B, C, M): inverse-distance interpolation from the
    k nearest voxel centres, 1x1 conv (bias-free, as MinkowskiConvolution), LayerNorm, GELU. The 1x1 conv runs after
    the interpolation (both linear, weights summing to 1: the same result) on the M points rather than the voxels."""

    def __init__(self, in_channels: int, out_channels: int, step: float, k: int = 3) -> None:
        super().__init__()
        self.step, self.k = step, k
        self.proj = nn.Conv1d(in_channels, out_channels, 1, bias=False)
        self.norm = nn.LayerNorm(out_channels, eps=1e-6)
        self.act = nn.GELU()

    def forward(self, voxels: SparseVoxels, xyz: torch.Tensor) -> torch.Tensor:
        centres, feats = voxels.padded(self.step)  # missing rows: far away, zero features
        interpolated = self.proj(three_nn_interpolate(xyz, centres, feats, self.k))
        return self.act(self.norm(interpolated.transpose(1, 2))).transpose(1, 2)


class FrequencyGuidedFusion(nn.Module):
    """FGFM (eq. 1-9): point features F_p and voxel features F_v (B, C, N), neighbours idx (B, N, K) -> (B, C, N)."""

    def __init__(self, channels: int, low_bands: int, aggregation: BandAggregation = "mean") -> None:
        super().__init__()
        self.low_bands, self.aggregation = low_bands, aggregation
        self.high_gate = nn.Conv1d(channels + 1, channels, 1)  # phi_h of eq. 5 (SA-HFE)
        self.low_gate = nn.Conv1d(channels + 1, channels, 1)  # phi_l of eq. 7 (CA-LFE)

    def forward(self, f_p: torch.Tensor, f_v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        B, N, K = idx.shape
        rows = f_p.transpose(1, 2)  # (B, N, C)
        step = max(MIN_CHUNK_POINTS, CHUNK_VALUES // max(1, B * K * f_p.shape[1]))
        parts = [self._fuse(rows, f_p[..., lo : lo + step], f_v[..., lo : lo + step], idx[:, lo : lo + step])
                 for lo in range(0, N, step)]  # a chunk of points at a time: the (B, K, n, C) spectra stay in cache
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def _fuse(self, rows: torch.Tensor, f_p: torch.Tensor, f_v: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Eq. 1-9 for n points: rows (B, N, C) all point features, f_p and f_v (B, C, n), idx (B, n, K)."""
        B, n, K = idx.shape
        C = rows.shape[2]
        neighbourhood = index_points(rows, idx.transpose(1, 2))  # (B, K, n, C): each point's K neighbours, self first
        z = (_dct(K, rows) @ neighbourhood.view(B, K, n * C)).view(B, K, n, C)  # eq. 1: orthonormal DCT-II along K
        z_low, z_high = z[:, : self.low_bands], z[:, self.low_bands :]  # eq. 2-3
        e_high = _l1_energy(z_high)  # eq. 4: (B, 1, n)
        e_low = _l1_energy(z_low)
        g_high = torch.sigmoid(self.high_gate(torch.cat([f_v, e_high], dim=1)))  # eq. 5
        g_low = torch.sigmoid(self.low_gate(torch.cat([f_v, e_low], dim=1)))  # eq. 7
        f_p_high = f_p + g_high * self._aggregate(z_high)  # eq. 6 (the gate is constant along the band)
        f_v_low = f_v + g_low * self._aggregate(z_low)  # eq. 8
        return f_p_high + f_v_low  # eq. 9

    def _aggregate(self, band: torch.Tensor) -> torch.Tensor:
        """Agg along the band of (B, k, N, C) coefficients -> (B, C, N)."""
        return (band.mean(dim=1) if self.aggregation == "mean" else band.sum(dim=1)).transpose(1, 2)


class EfficientTransformer(nn.Module):
    """Efficient attention + LayerNorm + FFN (post-norm, as PTC-Net's SA layer): (B, C, N) -> (B, C, N)."""

    def __init__(self, channels: int, heads: int, ffn_ratio: int) -> None:
        super().__init__()
        self.attention = EfficientAttention(channels, heads)
        self.norm1 = nn.LayerNorm(channels, eps=1e-6)
        self.ffn = nn.Sequential(nn.Conv1d(channels, ffn_ratio * channels, 1), nn.ReLU(inplace=True),
                                 nn.Conv1d(ffn_ratio * channels, channels, 1))
        self.norm2 = nn.LayerNorm(channels, eps=1e-6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = _channel_norm(self.norm1, x + self.attention(x))
        return _channel_norm(self.norm2, x + self.ffn(x))


class FGFStage(nn.Module):
    """One point-branch stage: kNN graph, EdgeConv + 1D conv (F_p), FTU (F_v), fusion, efficient transformer."""

    def __init__(self, in_channels: int, channels: int, voxel_channels: int, p: FGFNetParams) -> None:
        super().__init__()
        self.k = p.k_neighbors
        self.edge = EdgeConv(in_channels, channels, p.edge_negative_slope)
        self.point_conv = SharedMLP([channels, channels])
        self.ftu = FeatureTransformUnit(voxel_channels, channels, p.quantization_step, p.interpolation_k)
        self.fusion = FrequencyGuidedFusion(channels, p.low_frequency_bands, p.band_aggregation) if p.fusion == "fgfm" else None
        self.transformer = EfficientTransformer(channels, p.attention_heads, p.ffn_ratio)

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor, voxels: SparseVoxels) -> torch.Tensor:
        B, M, _ = xyz.shape
        idx = knn(xyz, xyz, self.k, self_index=torch.arange(M, device=xyz.device).expand(B, M))
        f_p = self.point_conv(self.edge(feats, idx))
        f_v = self.ftu(voxels, xyz)
        fused = f_p + f_v if self.fusion is None else self.fusion(f_p, f_v, idx)
        return self.transformer(fused)


class FGFNetwork(nn.Module):
    """The network: points (B, N, 3), FPS-ordered (the first stage_points[s] are stage s) -> (B, descriptor_dim)."""

    def __init__(self, p: FGFNetParams) -> None:
        super().__init__()
        self.p = p
        widths = [1, *p.voxel_channels]
        self.voxel_convs = nn.ModuleList(
            SparseConvBlock(c_in, c_out, k, s)
            for c_in, c_out, k, s in zip(widths[:-1], widths[1:], p.voxel_kernels, p.voxel_strides, strict=True))
        inputs = [3, *p.stage_channels[:-1]]
        self.stages = nn.ModuleList(
            FGFStage(c_in, c, p.voxel_channels[level], p)
            for c_in, c, level in zip(inputs, p.stage_channels, p.stage_voxel_levels, strict=True))
        self.head = SharedMLP([sum(p.stage_channels), *p.head_hidden, p.descriptor_dim])
        self.pool = GeM(p.gem_p, learn_p=p.learn_gem_p)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        voxels, _ = voxelize(points, self.p.quantization_step)
        levels = []
        for conv in self.voxel_convs:
            voxels = conv(voxels)
            levels.append(voxels)
        feats = points.transpose(1, 2)
        outputs, xyzs = [], []
        for stage, m, level in zip(self.stages, self.p.stage_points, self.p.stage_voxel_levels, strict=True):
            xyz = points[:, :m]
            feats = stage(xyz, feats[:, :, :m], levels[level])
            outputs.append(feats)
            xyzs.append(xyz)
        upsampled = [outputs[0]]  # every later stage interpolated onto the first stage's points
        upsampled += [three_nn_interpolate(xyzs[0], xyz, out) for xyz, out in zip(xyzs[1:], outputs[1:], strict=True)]
        descriptor = self.pool(self.head(torch.cat(upsampled, dim=1)))
        if self.p.normalize_descriptor:
            descriptor = nn.functional.normalize(descriptor, dim=1)
        return descriptor


class FGFNet(TorchDescriptorModel):
    """FGF-Net: hybrid voxel-point network with frequency-guided fusion; 256-d L2-normalised descriptors."""

    name = "fgf_net"
    Params = FGFNetParams

    @classmethod
    def check_preprocessing(cls, params: ModelParams, p: PreprocessConfig) -> None:
        super().check_preprocessing(params, p)
        step = getattr(params, "quantization_step", 1.0)
        if 1.0 / step > MAX_COORDINATE:
            raise ConfigError(f"fgf_net.quantization_step {step} puts normalised points beyond the voxel key range "
                              f"(+-{MAX_COORDINATE} voxels): use a step >= {1.0 / MAX_COORDINATE:.2g}")

    def build_network(self) -> nn.Module:
        return FGFNetwork(self.params)  # type: ignore[arg-type]

    @property
    def descriptor_dim(self) -> int:
        return self.params.descriptor_dim  # type: ignore[attr-defined]

    def network_scan(self, scan: PreparedScan) -> PreparedScan:
        """The scan with its first stage_points[0] points in FPS order (its stages take prefixes)."""
        return replace(scan, points=fps_reorder(scan.points, self.params.stage_points[0]))  # type: ignore[attr-defined]

    def to_tensors(self, batch: Sequence[PreparedScan]) -> dict[str, torch.Tensor]:
        """points (B, N, 3) of scans from views_of (network_scan: the first stage_points[0] in FPS order)."""
        if not batch:
            raise ConfigError("fgf_net: an empty batch has no descriptors")
        first = self.params.stage_points[0]  # type: ignore[attr-defined]
        sizes = {len(s.points) for s in batch}
        if len(sizes) != 1 or min(sizes) < first:
            raise ConfigError(f"fgf_net needs scans of {self.input_points} points each (at least {first}), "
                              f"got sizes {sorted(sizes)}")
        return {"points": torch.from_numpy(np.stack([s.points for s in batch]).astype(np.float32, copy=False))}


def _l1_energy(band: torch.Tensor) -> torch.Tensor:
    """Eq. 4: per point, the mean |coefficient| over channels and band of (B, k, N, C) coefficients -> (B, 1, N)."""
    k, C = band.shape[1], band.shape[3]
    return (torch.linalg.vector_norm(band, ord=1, dim=(1, 3)) / (k * C)).unsqueeze(1)


def _dct(n: int, like: torch.Tensor) -> torch.Tensor:
    """The cached (n, n) DCT-II matrix on the input's device and dtype."""
    return dct_matrix(n, like.device, like.dtype)


def _channel_norm(norm: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    """LayerNorm over the channels of (B, C, N) features."""
    return norm(x.transpose(1, 2)).transpose(1, 2)
