"""MPOE-Net (Tang, Ye, Zhang: Multi-scale Point Octree Encoding Network for point cloud place recognition).

    4096 normalised points, reordered once per scan so that the first m_1 are their FPS order (network_scan)
    4 x [ PointOE: the first m_i points (paper 2048/1024/512/256; CPU default 1024/512/256/128) of the previous
          stage's points; per point the nearest and the farthest neighbour within r_i (0.1/0.1/0.25/0.5) in each of
          the 8 octants (empty octant: itself), among the previous stage's points or the stage's own sample;
          each branch: (relative xyz ++ features) over the 8 octants, three convs kernel (1,2) stride (1,2)
          (8 -> 4 -> 2 -> 1: x, then y, then z); concat the two branches -> conv (1,2) -> C_i (64/128/256/512)
          -> grouped offset attention (G=8) ]                                        = F_1 .. F_4
    multi-NetVLAD: F'_4 = MLP(F_4), F'_i = MLP(F_i ++ interp(F'_{i+1})) (PointNet++ feature propagation);
          one NetVLAD per scale, concat, FC, BN, context gating, L2 normalisation -> 256-d

Tags in Params: [P] the paper; [R] reference code (SOE-Net, Yan-Xia/SOE-Net: same authors' lineage, PointOE and
the loss; PointSIFT; PCT for the offset attention's LBR); [C] our choice. The paper gives no widths for the
PointOE convs, the propagation MLPs or the NetVLAD heads: the CPU default (config/mpoe_net.yaml) sizes them to
a <= 10 MiB checkpoint and the 100 ms per-scan budget; config/mpoe_net_paper.yaml is the paper-size variant.

Descriptors are L2-normalised (L2 distance in [0, 2]) [R SOE-Net l2_normalize]. The network takes normalised
points (preprocessing.normalize: true) whose first stage_points[0] rows are in FPS order.

Training (not here; the training issue): hardest-positive/hardest-negative quadruplet loss [P, R SOE-Net
HPHN_quadruplet_loss], margin 0.5, squared L2 distances; 1 query, 2 positives, 14 negatives (+1 other negative);
Adam, lr 1e-4 halved every 5 epochs, 30 epochs [P]; SOE-Net [R] trains on randomly rotated tuples and mines hard
negatives (the 5 hardest of 4000 sampled negatives per query, from cached descriptors).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.models.base import ModelParams
from lpr_core.models.torch_model import TorchDescriptorModel
from lpr_core.nn.mlp import SharedMLP
from lpr_core.nn.neighbors import index_points, octant_search
from lpr_core.nn.offset_attention import GroupedOffsetAttention
from lpr_core.nn.pooling import ContextGating, NetVLAD
from lpr_core.nn.propagation import FeaturePropagation
from lpr_core.nn.sampling import fps_reorder
from lpr_core.preprocess import PreparedScan

# octant_search numbers octants 4*(dx>0) + 2*(dy>0) + (dz>0); the paper's convs merge along x first (V_x, then
# V_xy, V_xyz), so the 8 columns are put in the order 4*(dz>0) + 2*(dy>0) + (dx>0): each (1,2) stride-2 conv then
# pairs the two octants that differ in x, then in y, then in z.
XYZ_ORDER = [4 * (n & 1) + (n & 2) + (n >> 2) for n in range(8)]
NORM_EPS = 1e-12


@dataclass(frozen=True)
class MPOENetParams(ModelParams):
    input_points: int = 4096  # [P] points per cloud
    stage_points: tuple[int, ...] = (1024, 512, 256, 128)  # [C] FPS sizes; the paper's 2048/1024/512/256 [P] miss 100 ms
    radii: tuple[float, ...] = (0.1, 0.1, 0.25, 0.5)  # [P] octant search radii (normalised units)
    widths: tuple[int, ...] = (64, 128, 256, 512)  # [C] C_i, each stage's output width
    branch_widths: tuple[int, ...] = (64, 64, 128, 256)  # [R SOE-Net pointSIFT_module out_channel] branch conv width
    share_branches: bool = False  # [C] one conv stack for the nearest and the farthest branch (halves its weights)
    search_ref: Literal["previous", "sampled"] = "sampled"  # [C] where the octant neighbours come from: the stage's
    # own FPS sample (the paper's "S8N ... of the new feature matrix" read literally; ~4x cheaper at stage 1, which then
    # sees only its 1024 points) or the previous stage's points ("previous": PointNet++ convention, stage 1 all 4096)
    attention_groups: int = 8  # [P] G of the grouped offset attention
    attention: tuple[bool, ...] = (True, True, True, True)  # [P] grouped offset attention after each stage
    fp_widths: tuple[int, ...] = (64, 64, 64, 64)  # [C] width of F'_1..F'_4 (F'_4 = MLP(F_4), nothing above it)
    clusters: tuple[int, ...] = (16, 16, 16, 16)  # [C] NetVLAD clusters per scale; 64 [R SOE-Net] in the paper file
    vlad_dims: tuple[int, ...] = (32, 32, 32, 32)  # [C] output of each scale's NetVLAD (before the concat)
    fc_rank: int = 0  # [C] rank of each NetVLAD's factorised FC (0: full clusters*C x vlad_dim)
    descriptor_dim: int = 256  # [P]
    head_bn_eps: float = 1e-5  # [C] eps of the BatchNorm after the FC (torch's default). Untrained, with frozen
    # backbone statistics, the FC's outputs vary with variance ~5e-11 from scan to scan (16 KITTI scans; 2e-9 for
    # the shipped weights), far below 1e-5: that BatchNorm does not standardise them, so a shrinking variance shrinks
    # every distance; 1e-12 standardises them

    def __post_init__(self) -> None:
        stages = len(self.stage_points)
        if stages < 1:
            raise ConfigError("mpoe_net.stage_points must name at least one stage")
        for name in ("radii", "widths", "branch_widths", "attention", "fp_widths", "clusters", "vlad_dims"):
            if len(getattr(self, name)) != stages:
                raise ConfigError(f"mpoe_net.{name} needs one value per stage ({stages}), got {getattr(self, name)}")
        sizes = (self.input_points, *self.stage_points)
        if any(b < 1 or b > a for a, b in itertools.pairwise(sizes)):
            raise ConfigError(f"mpoe_net.stage_points must be positive and non-increasing from input_points "
                              f"({self.input_points}), got {self.stage_points}")
        if not self.head_bn_eps > 0:
            raise ConfigError(f"mpoe_net.head_bn_eps must be > 0, got {self.head_bn_eps}")
        if self.search_ref not in ("previous", "sampled"):
            raise ConfigError(f"mpoe_net.search_ref must be previous or sampled, not {self.search_ref!r}")
        if any(r <= 0 for r in self.radii):
            raise ConfigError(f"mpoe_net.radii must be positive, got {self.radii}")
        counts = (*self.widths, *self.branch_widths, *self.fp_widths, *self.clusters, *self.vlad_dims,
                  self.descriptor_dim, self.attention_groups)
        if any(c < 1 for c in counts) or self.fc_rank < 0:
            raise ConfigError("mpoe_net widths, clusters, dims and attention_groups must be positive, fc_rank >= 0")
        bad = [w for w, on in zip(self.widths, self.attention, strict=True) if on and w % self.attention_groups]
        if bad:
            raise ConfigError(f"mpoe_net.widths {bad} with attention must be multiples of attention_groups "
                              f"({self.attention_groups})")


class PairConv(nn.Module):
    """A conv with kernel (1, 2) and stride (1, 2) along the neighbour axis, then BN and ReLU, on channels-last
    input (B, M, K, C) -> (B, M, K/2, C_out): one orientation-encoding step (8 -> 4 -> 2 -> 1 octants).
    Written as a Linear on each concatenated pair (weight[:, k*C + c] = conv2d weight[:, c, 0, k]), ~2.5x faster
    than nn.Conv2d with this kernel on the CPU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.linear = nn.Linear(2 * in_channels, out_channels, bias=False)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, M, K, channels = x.shape
        if channels != self.in_channels or K % 2:
            raise ConfigError(f"PairConv({self.in_channels}) takes (B, M, even K, {self.in_channels}), got {tuple(x.shape)}")
        y = self.linear(x.reshape(B, M, K // 2, 2 * channels))
        return nn.functional.relu(self.bn(y.reshape(-1, self.out_channels))).reshape(B, M, K // 2, self.out_channels)


class PointOE(nn.Module):
    """Point octree encoding: nearest- and farthest-per-octant neighbourhoods, three (1,2) convs per branch, merged.

    forward(xyz (B, N, 3), feats (B, N, C_in) channels-last or None, m) -> (B, m, out_channels) for the first m
    points of xyz."""

    def __init__(self, in_channels: int, branch_channels: int, out_channels: int, radius: float,
                 share_branches: bool = False) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.radius = radius
        cin = in_channels + 3  # relative xyz ++ neighbour features [R PointSIFT use_xyz]

        def branch() -> nn.Sequential:
            return nn.Sequential(PairConv(cin, branch_channels), PairConv(branch_channels, branch_channels),
                                 PairConv(branch_channels, branch_channels))

        self.nearest = branch()
        self.farthest = self.nearest if share_branches else branch()
        self.merge = PairConv(branch_channels, out_channels)

    def group(self, xyz: torch.Tensor, feats: torch.Tensor | None, idx: torch.Tensor) -> torch.Tensor:
        """(B, m, 8, 3 + C_in): each neighbour's offset from its query point, then its features."""
        rel = index_points(xyz, idx) - xyz[:, : idx.shape[1]].unsqueeze(2)
        return rel if feats is None else torch.cat([rel, index_points(feats, idx)], dim=-1)

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None, m: int) -> torch.Tensor:
        if (feats is None) != (self.in_channels == 0) or (feats is not None and feats.shape[-1] != self.in_channels):
            got = None if feats is None else tuple(feats.shape)
            raise ConfigError(f"PointOE expects {self.in_channels} input feature channels (last axis), got {got}")
        query = xyz[:, :m]
        encoded = []
        for mode, branch in (("nearest", self.nearest), ("farthest", self.farthest)):
            idx = octant_search(query, xyz, self.radius, mode)[..., XYZ_ORDER]
            encoded.append(branch(self.group(xyz, feats, idx)))  # (B, m, 1, branch)
        return self.merge(torch.cat(encoded, dim=2)).squeeze(2)


class MPOENetwork(nn.Module):
    """The MPOE-Net graph: forward(points (B, N, 3), first stage_points[0] rows in FPS order) -> (B, D)."""

    def __init__(self, p: MPOENetParams) -> None:
        super().__init__()
        self.stage_points = p.stage_points
        self.search_ref = p.search_ref
        cin = (0, *p.widths[:-1])
        self.encoders = nn.ModuleList(
            PointOE(c, b, w, r, p.share_branches) for c, b, w, r in zip(cin, p.branch_widths, p.widths, p.radii, strict=True))
        self.attentions = nn.ModuleList(
            GroupedOffsetAttention(w, p.attention_groups) if on else nn.Identity()
            for w, on in zip(p.widths, p.attention, strict=True))
        # F'_i = MLP(F_i ++ interp(F'_{i+1})), from the coarsest scale down; F'_4 = MLP(F_4)
        self.top = SharedMLP([p.widths[-1], p.fp_widths[-1]])
        self.propagations = nn.ModuleList(
            FeaturePropagation(p.fp_widths[i + 1], p.widths[i], [p.fp_widths[i]]) for i in range(len(p.widths) - 1))
        rank = p.fc_rank or None
        self.vlads = nn.ModuleList(
            NetVLAD(c, k, d, gating=False, fc_rank=rank) for c, k, d in zip(p.fp_widths, p.clusters, p.vlad_dims, strict=True))
        self.fc = nn.Linear(sum(p.vlad_dims), p.descriptor_dim, bias=False)
        self.bn = nn.BatchNorm1d(p.descriptor_dim, eps=p.head_bn_eps)
        self.gating = ContextGating(p.descriptor_dim)

    def encode(self, points: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per stage the points (prefixes of `points`) and their attention-refined features F_i (B, C_i, m_i)."""
        xyz, feats = points, None
        all_xyz, all_feats = [], []
        for encoder, attention, m in zip(self.encoders, self.attentions, self.stage_points, strict=True):
            if self.search_ref == "sampled":
                xyz, feats = xyz[:, :m], None if feats is None else feats[:, :m]
            refined = attention(encoder(xyz, feats, m).transpose(1, 2))  # (B, C_i, m): attention is channels-first
            feats = refined.transpose(1, 2).contiguous()  # the next PointOE gathers rows: channels-last
            xyz = xyz[:, :m]
            all_xyz.append(xyz)
            all_feats.append(refined)
        return all_xyz, all_feats

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz, feats = self.encode(points)
        scales = [self.top(feats[-1])]
        for i in range(len(self.propagations) - 1, -1, -1):
            scales.insert(0, self.propagations[i](xyz[i], xyz[i + 1], feats[i], scales[0]))
        pooled = torch.cat([vlad(f) for vlad, f in zip(self.vlads, scales, strict=True)], dim=1)
        out = self.gating(self.bn(self.fc(pooled)))
        return nn.functional.normalize(out, dim=1, eps=NORM_EPS)


class MPOENet(TorchDescriptorModel):
    """MPOE-Net as a descriptor model: 4096 normalised points -> 256-d L2-normalised descriptor."""

    name = "mpoe_net"
    Params = MPOENetParams
    params: MPOENetParams

    def build_network(self) -> nn.Module:
        return MPOENetwork(self.params)

    @property
    def descriptor_dim(self) -> int:
        return self.params.descriptor_dim

    def network_scan(self, scan: PreparedScan) -> PreparedScan:
        """The scan reordered so that its first stage_points[0] points are their FPS order (one FPS per scan, its
        turned copies keep it; every stage takes a prefix)."""
        return replace(scan, points=fps_reorder(scan.points, self.params.stage_points[0]))
