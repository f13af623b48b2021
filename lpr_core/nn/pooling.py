"""Global pooling of per-point features into one descriptor: GeM, NetVLAD (PointNetVLAD's NetVLADLoupe) and the
context gating that follows it. Parameter names follow cattaneod/PointNetVlad-Pytorch, so its weights map over."""

from __future__ import annotations

import math

import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.nn.sampling import check_positive_int


class GeM(nn.Module):
    """Generalised-mean pooling over points, (B, C, N) -> (B, C): (mean x^p)^(1/p), p learnable by default (MinkLoc3D)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6, learn_p: bool = True) -> None:
        super().__init__()
        if not p > 0 or not eps > 0:
            raise ConfigError(f"GeM needs p > 0 and eps > 0, got p={p}, eps={eps}")
        initial = torch.full((1,), float(p))
        if learn_p:
            self.p = nn.Parameter(initial)
        else:
            self.register_buffer("p", initial)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, N) (or (B, C, ...) pooled over all trailing dims) -> (B, C)."""
        if x.dim() < 3:
            raise ConfigError(f"GeM expects (B, C, N) features, got shape {tuple(x.shape)}")
        return x.flatten(2).clamp(min=self.eps).pow(self.p).mean(-1).pow(1.0 / self.p)


class ContextGating(nn.Module):
    """x * sigmoid(BN(x W)) (B, D) -> (B, D): learned re-weighting of descriptor dimensions (PointNetVLAD's GatingContext)."""

    def __init__(self, dim: int, batch_norm: bool = True) -> None:
        super().__init__()
        check_positive_int(dim, "dim")
        self.gating_weights = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bn1 = nn.BatchNorm1d(dim) if batch_norm else None
        self.gating_biases = None if batch_norm else nn.Parameter(torch.randn(dim) / math.sqrt(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D) -> (B, D)."""
        gates = x @ self.gating_weights
        gates = self.bn1(gates) if self.bn1 is not None else gates + self.gating_biases
        return x * torch.sigmoid(gates)


class NetVLAD(nn.Module):
    """NetVLAD pooling (B, C, N) -> (B, output_dim), as NetVLADLoupe: soft assignment (1x1 projection + BN + softmax
    over clusters), residuals to learnable centres, intra- then L2 normalisation, FC, BN, optional context gating.
    fc_rank: the clusters*C -> output_dim FC as two factors (clusters*C x rank, rank x output_dim): a full 64 x 1024
    -> 256 FC is 16.8M parameters, rank 64 makes it 4.2M."""

    def __init__(self, feature_dim: int, clusters: int, output_dim: int, gating: bool = True, fc_rank: int | None = None,
                 *, batch_norm: bool = True) -> None:
        super().__init__()
        for value, name in ((feature_dim, "feature_dim"), (clusters, "clusters"), (output_dim, "output_dim")):
            check_positive_int(value, name)
        if fc_rank is not None:
            check_positive_int(fc_rank, "fc_rank")
        self.feature_dim, self.clusters, self.output_dim, self.fc_rank = feature_dim, clusters, output_dim, fc_rank
        scale = 1.0 / math.sqrt(feature_dim)
        self.cluster_weights = nn.Parameter(torch.randn(feature_dim, clusters) * scale)
        self.cluster_weights2 = nn.Parameter(torch.randn(1, feature_dim, clusters) * scale)  # the centres
        self.bn1 = nn.BatchNorm1d(clusters) if batch_norm else None
        self.cluster_biases = None if batch_norm else nn.Parameter(torch.randn(clusters) * scale)
        vlad_dim = clusters * feature_dim
        if fc_rank is None:
            self.hidden1_weights = nn.Parameter(torch.randn(vlad_dim, output_dim) * scale)
        else:  # same output scale as the full FC: var = rank * (1/C) * (1/rank)
            self.hidden1_weights_a = nn.Parameter(torch.randn(vlad_dim, fc_rank) * scale)
            self.hidden1_weights_b = nn.Parameter(torch.randn(fc_rank, output_dim) / math.sqrt(fc_rank))
        self.bn2 = nn.BatchNorm1d(output_dim)
        self.context_gating = ContextGating(output_dim, batch_norm=batch_norm) if gating else None

    def vlad_vector(self, x: torch.Tensor) -> torch.Tensor:
        """The intra- and L2-normalised VLAD vector (B, C * clusters), C-major as in NetVLADLoupe, before the FC."""
        if x.dim() == 4 and x.shape[-1] == 1:  # PointNetVLAD's (B, C, N, 1) layout
            x = x.squeeze(-1)
        if x.dim() != 3 or x.shape[1] != self.feature_dim:
            raise ConfigError(f"NetVLAD expects (B, {self.feature_dim}, N) features, got shape {tuple(x.shape)}")
        logits = torch.einsum("bcn,ck->bkn", x, self.cluster_weights)
        logits = self.bn1(logits) if self.bn1 is not None else logits + self.cluster_biases[:, None]
        assignment = torch.softmax(logits, dim=1)  # (B, K, N): over clusters
        centres = assignment.sum(-1).unsqueeze(1) * self.cluster_weights2  # (B, C, K)
        vlad = torch.einsum("bkn,bcn->bck", assignment, x) - centres
        vlad = nn.functional.normalize(vlad, p=2, dim=1)  # intra-normalisation, per cluster
        return nn.functional.normalize(vlad.flatten(1), p=2, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, N) -> (B, output_dim)."""
        out = self.bn2(self._fc(self.vlad_vector(x)))
        return self.context_gating(out) if self.context_gating is not None else out

    def _fc(self, vlad: torch.Tensor) -> torch.Tensor:
        if self.fc_rank is None:
            return vlad @ self.hidden1_weights
        return (vlad @ self.hidden1_weights_a) @ self.hidden1_weights_b  # never forms the full matrix
