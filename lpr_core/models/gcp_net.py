"""GCP-Net (Graph Convolution with Pooling for place recognition), after the paper and its closest reference code
(yunpal/SBDD-Net by the same author, built on zhihao-lin/3dgcn).

    4096 points -> kNN-20 graph -> surface conv (32) -> graph conv 64 -> graph max-pool (1/4) -> 1024 points
    -> kNN-20 -> graph conv 128 -> graph conv 256 -> graph max-pool (1/4) -> 256 points -> kNN-20 -> graph conv C
    -> NetVLAD (+ context gating) -> descriptor, L2-normalised (L2 distances lie in [0, 2]).

ReLU follows every graph convolution but the last, as in the reference; there is no batch norm in the backbone.
Each level builds its own kNN graph (neighbours exclude the point itself); each pooling reuses the first 4 of
them. The paper-size head (64 clusters x 1024-d into a 256-d FC, 16.8M parameters, 67 MB) is
config/gcp_net_paper.yaml; the default (16 clusters x 512-d, full FC, 2.5M parameters, < 10 MB) fits a shipped
checkpoint. Pooling keeps a random subset in training (as the paper) and, in eval mode, a prefix of the order
network_scan gives the points, so the descriptor does not depend on the order of the points: an FPS order (default)
or `hash_order` (a uniform random subset fixed by the exact coordinates: a float-level change of the input, such as
turning a scan by 180 degrees twice, draws another subset, and the shipped checkpoint's descriptors then move by
about its calibrated threshold; FPS keeps the same, evenly spread points). `train_pooling: prefix` pools those
prefixes in training as well, so training sees the subsets inference uses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.models.base import ModelParams
from lpr_core.models.torch_model import TorchDescriptorModel
from lpr_core.nn.graph_conv import GraphConv, GraphMaxPool, SurfaceConv, graph_neighbors, hash_order, neighbor_directions
from lpr_core.nn.pooling import NetVLAD
from lpr_core.nn.sampling import fps_permutation
from lpr_core.preprocess import PreparedScan

PoolOrder = Literal["hash", "fps"]
TrainPooling = Literal["random", "prefix"]


@dataclass(frozen=True)
class GCPNetParams(ModelParams):
    input_points: int = 4096  # [P] submaps of 4096 points
    neighbors: int = 20  # [P] kNN graph of every graph convolution (the point itself excluded)
    supports: int = 1  # [P] support number of each 3D-GCN kernel
    surface_channels: int = 32  # [R SBDD-Net] kernels of the surface convolution
    conv1_channels: int = 64  # [R] at 4096 points
    conv2_channels: int = 128  # [R] at 1024 points
    conv3_channels: int = 256  # [R] at 1024 points
    conv4_channels: int = 512  # [C] at 256 points (1024 [R]); the NetVLAD feature size
    pool_rate: int = 4  # [R 3dgcn] each graph max-pool keeps 1/4 of the points
    pool_neighbors: int = 4  # [R 3dgcn] max over the 4 nearest other points
    pool_order: PoolOrder = "fps"  # [C] which points eval-mode pooling keeps: fps prefixes or hash (random-like)
    train_pooling: TrainPooling = "random"  # [P] training pools random subsets; prefix: the eval-mode prefixes too
    clusters: int = 16  # [C] NetVLAD clusters (64 [P]); 16 x 512 into a full FC keeps the checkpoint < 10 MB
    fc_rank: int = 0  # [C] 0: full NetVLAD FC; r > 0: two factors through rank r (smaller checkpoints)
    gating: bool = True  # [P/R PointNetVLAD] context gating after the NetVLAD FC
    descriptor_dim: int = 256  # [C] NetVLAD output (1024 in the reference code; 256 as PointNetVLAD)

    def __post_init__(self) -> None:
        for name in ("input_points", "neighbors", "supports", "surface_channels", "conv1_channels", "conv2_channels",
                     "conv3_channels", "conv4_channels", "pool_rate", "pool_neighbors", "clusters", "descriptor_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(f"gcp_net.{name} must be >= 1, got {getattr(self, name)}")
        if self.pool_order not in ("hash", "fps"):
            raise ConfigError(f"gcp_net.pool_order must be fps or hash, got {self.pool_order!r}")
        if self.train_pooling not in ("random", "prefix"):
            raise ConfigError(f"gcp_net.train_pooling must be random or prefix, got {self.train_pooling!r}")
        if self.fc_rank < 0:
            raise ConfigError(f"gcp_net.fc_rank must be >= 0 (0: full FC), got {self.fc_rank}")
        if self.pool_neighbors > self.neighbors:
            raise ConfigError(f"gcp_net.pool_neighbors ({self.pool_neighbors}) cannot exceed neighbors ({self.neighbors}): "
                              "the pooling reuses the convolution's graph")
        if self.input_points // self.pool_rate**2 < 1:
            raise ConfigError(f"gcp_net: {self.input_points} points cannot be pooled twice by {self.pool_rate}")


class GCPNetwork(nn.Module):
    """The GCP-Net network: points (B, N, 3), ordered as GCPNet.network_scan orders them -> (B, descriptor_dim)."""

    def __init__(self, p: GCPNetParams) -> None:
        super().__init__()
        self.neighbors = p.neighbors
        self.surface = SurfaceConv(p.surface_channels, p.supports)
        self.conv1 = GraphConv(p.surface_channels, p.conv1_channels, p.supports)
        random_subsets = p.train_pooling == "random"
        self.pool1 = GraphMaxPool(p.pool_rate, p.pool_neighbors, random_in_training=random_subsets)
        self.conv2 = GraphConv(p.conv1_channels, p.conv2_channels, p.supports)
        self.conv3 = GraphConv(p.conv2_channels, p.conv3_channels, p.supports)
        self.pool2 = GraphMaxPool(p.pool_rate, p.pool_neighbors, random_in_training=random_subsets)
        self.conv4 = GraphConv(p.conv3_channels, p.conv4_channels, p.supports)
        self.vlad = NetVLAD(p.conv4_channels, p.clusters, p.descriptor_dim, gating=p.gating, fc_rank=p.fc_rank or None)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        xyz = points
        idx = graph_neighbors(xyz, self.neighbors)
        dirs = neighbor_directions(xyz, idx)
        f = torch.relu(self.surface(dirs))
        f = torch.relu(self.conv1(f, idx, dirs))
        xyz, f, _ = self.pool1(xyz, f, idx)  # 4096 -> 1024
        idx = graph_neighbors(xyz, self.neighbors)
        dirs = neighbor_directions(xyz, idx)
        f = torch.relu(self.conv2(f, idx, dirs))
        f = torch.relu(self.conv3(f, idx, dirs))
        xyz, f, _ = self.pool2(xyz, f, idx)  # 1024 -> 256
        idx = graph_neighbors(xyz, self.neighbors)
        f = self.conv4(f, idx, neighbor_directions(xyz, idx))
        return nn.functional.normalize(self.vlad(f), dim=1)


class GCPNet(TorchDescriptorModel):
    name = "gcp_net"
    Params = GCPNetParams
    params: GCPNetParams

    def build_network(self) -> nn.Module:
        return GCPNetwork(self.params)

    @property
    def descriptor_dim(self) -> int:
        return self.params.descriptor_dim

    def network_scan(self, scan: PreparedScan) -> PreparedScan:
        """The scan with its points in the order whose prefixes the eval-mode pooling keeps (see pool_order)."""
        return replace(scan, points=self.point_order(scan.points))

    def point_order(self, points: np.ndarray) -> np.ndarray:
        """The scan's points reordered for the pooling: by coordinate hash, or FPS first (fixed by the point set)."""
        if self.params.pool_order == "fps":
            return points[fps_permutation(points, len(points) // self.params.pool_rate)]
        return points[hash_order(points)]
