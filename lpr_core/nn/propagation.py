"""PointNet++ feature propagation: inverse-distance interpolation from k nearest sources, skip concat, shared MLP."""

from __future__ import annotations

import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.nn.mlp import SharedMLP
from lpr_core.nn.neighbors import gather_features, knn_search

INTERPOLATION_EPS = 1e-8  # PointNet++'s guard: a target on a source point takes (almost) that source's features


def three_nn_interpolate(target_xyz: torch.Tensor, source_xyz: torch.Tensor, source_feats: torch.Tensor, k: int = 3,
                         *, squared_distance: bool = False) -> torch.Tensor:
    """(B, C, M) features at the targets: sum_i w_i f_i over the k nearest sources, w_i ~ 1 / (d_i + eps), normalised
    (d Euclidean; squared_distance=True weighs by 1 / d^2 as some PointNet++ ports do). Fewer than k sources: all of
    them. The weights carry no gradient to the coordinates (as in PointNet++); the features do."""
    if source_feats.dim() != 3 or source_feats.shape[0] != source_xyz.shape[0] or source_feats.shape[2] != source_xyz.shape[1]:
        raise ConfigError(f"source_feats must be (B, C, N) matching source_xyz {tuple(source_xyz.shape)}, "
                          f"got {tuple(source_feats.shape)}")
    d2, idx = knn_search(target_xyz, source_xyz, min(k, source_xyz.shape[1]))
    dist = d2 if squared_distance else d2.clamp(min=0).sqrt()
    weights = 1.0 / (dist + INTERPOLATION_EPS)
    weights = (weights / weights.sum(-1, keepdim=True)).to(source_feats.dtype)  # (B, M, k)
    return (gather_features(source_feats, idx) * weights.unsqueeze(1)).sum(-1)


class FeaturePropagation(nn.Module):
    """Upsample source features onto target points (3-NN interpolation), concat the targets' own (skip) features,
    shared MLP (Conv1d + BN + ReLU): forward(...) -> (B, mlp[-1], M)."""

    def __init__(self, in_channels: int, skip_channels: int, mlp: list[int]) -> None:
        super().__init__()
        if skip_channels < 0 or not mlp:
            raise ConfigError(f"FeaturePropagation needs skip_channels >= 0 and a non-empty mlp, got {skip_channels}, {mlp}")
        self.in_channels, self.skip_channels = in_channels, skip_channels
        self.mlp = SharedMLP([in_channels + skip_channels, *mlp])

    def forward(self, target_xyz: torch.Tensor, source_xyz: torch.Tensor, target_feats: torch.Tensor | None,
                source_feats: torch.Tensor) -> torch.Tensor:
        """target_xyz (B, M, 3), source_xyz (B, N, 3), target_feats (B, skip, M) or None, source_feats (B, in, N)."""
        if source_feats.shape[1] != self.in_channels:
            raise ConfigError(f"FeaturePropagation expects {self.in_channels} source channels, got {source_feats.shape[1]}")
        B, M = target_xyz.shape[:2]
        interpolated = three_nn_interpolate(target_xyz, source_xyz, source_feats)  # one source: copied to every target
        if self.skip_channels:
            if target_feats is None or tuple(target_feats.shape) != (B, self.skip_channels, M):
                got = None if target_feats is None else tuple(target_feats.shape)
                raise ConfigError(f"FeaturePropagation expects target_feats of shape ({B}, {self.skip_channels}, {M}), got {got}")
            interpolated = torch.cat([interpolated, target_feats], dim=1)
        elif target_feats is not None:
            raise ConfigError("FeaturePropagation was built with skip_channels=0 but got target_feats")
        return self.mlp(interpolated)
