"""The papers' losses, mined inside the batch: every cloud is embedded once per step and its positives and
negatives are taken from the same batch (as MinkLoc3Dv2 does), since tuple losses that embed 20 clouds per query
are unaffordable on this CPU. Each takes embeddings (B x D) and the batch's positive and negative masks (B x B
bool, from lpr_core.datasets.mining.PlaceIndex.pair_masks) and returns a scalar and statistics.

- fgf_net: truncated Smooth-AP (tau 0.01, the k nearest positives)            [P, R jac99/MinkLoc3Dv2]
- mmdf: contrastive with a margin on Euclidean distance                        [P]
- gcp_net: lazy quadruplet (alpha 0.5, beta 0.2)                               [P, R PointNetVLAD]
- mpoe_net: hardest-positive / hardest-negative quadruplet (margin 0.5)        [P, R SOE-Net]
- ptnet_plt: triplet margin (batch-hard)                                       [P]
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

BIG = 1e4


@dataclass(frozen=True)
class LossConfig:
    name: str = "triplet"  # triplet | lazy_quadruplet | hard_quadruplet | contrastive | truncated_smooth_ap
    margin: float = 0.2  # triplet / first quadruplet term / contrastive negatives
    second_margin: float = 0.2  # quadruplet second term
    tau: float = 0.01  # Smooth-AP sigmoid temperature
    positives_per_query: int = 4  # Smooth-AP: the k nearest positives count
    positive_margin: float = 0.0  # contrastive: positives closer than this cost nothing


def distances(embeddings: Tensor) -> Tensor:
    """B x B Euclidean distances, with a safe gradient at zero."""
    squared = torch.cdist(embeddings, embeddings).pow(2)
    return torch.sqrt(squared.clamp_min(1e-12))


def _hardest(d: Tensor, positive: Tensor, negative: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per anchor with a positive and a negative: the hardest positive distance, the hardest negative distance,
    and which anchors qualify."""
    valid = positive.any(dim=1) & negative.any(dim=1)
    hardest_pos = torch.where(positive, d, torch.full_like(d, -BIG)).max(dim=1).values
    hardest_neg = torch.where(negative, d, torch.full_like(d, BIG)).min(dim=1).values
    return hardest_pos, hardest_neg, valid


def triplet(e: Tensor, positive: Tensor, negative: Tensor, c: LossConfig) -> tuple[Tensor, dict]:
    d = distances(e)
    hp, hn, valid = _hardest(d, positive, negative)
    loss = torch.relu(hp - hn + c.margin)[valid]
    return _mean(loss), _stats(loss, d, positive, negative)


def hard_quadruplet(e: Tensor, positive: Tensor, negative: Tensor, c: LossConfig) -> tuple[Tensor, dict]:
    """SOE-Net's: [m1 + hardest d(a,p) - hardest d(a,n)]+ + [m2 + hardest d(a,p) - min over negatives n of
    d(n, n*)]+, n* the hardest negative of n among the anchor's negatives (a pair not involving the anchor)."""
    d = distances(e)
    hp, hn, valid = _hardest(d, positive, negative)
    first = torch.relu(hp - hn + c.margin)
    # second term: the closest pair of two of the anchor's negatives that are also negatives of each other
    pair_ok = negative.unsqueeze(2) & negative.unsqueeze(1) & negative.unsqueeze(0)  # [a, n, n*]
    pair_d = torch.where(pair_ok, d.unsqueeze(0).expand_as(pair_ok), torch.full_like(pair_ok, BIG, dtype=d.dtype))
    closest = pair_d.flatten(1).min(dim=1).values
    second = torch.where(closest < BIG / 2, torch.relu(hp - closest + c.second_margin), torch.zeros_like(hp))
    loss = (first + second)[valid]
    return _mean(loss), _stats(loss, d, positive, negative)


def lazy_quadruplet(e: Tensor, positive: Tensor, negative: Tensor, c: LossConfig) -> tuple[Tensor, dict]:
    """PointNetVLAD's: max over negatives of [alpha + best d(a,p) - d(a,n)]+ plus max over negatives of
    [beta + best d(a,p) - d(n*, n)]+, best = the nearest positive, n* one extra negative of the anchor that is a
    negative of all of them (here: the anchor's negative farthest from the anchor)."""
    d = distances(e)
    valid = positive.any(dim=1) & negative.any(dim=1)
    best_pos = torch.where(positive, d, torch.full_like(d, BIG)).min(dim=1).values
    first = torch.where(negative, torch.relu(c.margin + best_pos[:, None] - d), torch.zeros_like(d)).max(dim=1).values
    extra = torch.where(negative, d, torch.full_like(d, -BIG)).argmax(dim=1)  # n*
    other = negative & negative[extra]  # the anchor's negatives that are negatives of n* too
    second = torch.where(other, torch.relu(c.second_margin + best_pos[:, None] - d[extra]), torch.zeros_like(d)).max(dim=1).values
    loss = (first + second)[valid]
    return _mean(loss), _stats(loss, d, positive, negative)


def contrastive(e: Tensor, positive: Tensor, negative: Tensor, c: LossConfig) -> tuple[Tensor, dict]:
    """Hadsell et al.: positives pulled in (d - positive_margin)^2, negatives pushed past the margin (margin - d)^2."""
    d = distances(e)
    pos = torch.relu(d - c.positive_margin).pow(2)[positive]
    neg = torch.relu(c.margin - d).pow(2)[negative]
    loss = torch.cat([pos, neg])
    return _mean(loss), _stats(loss, d, positive, negative)


def truncated_smooth_ap(e: Tensor, positive: Tensor, negative: Tensor, c: LossConfig) -> tuple[Tensor, dict]:
    """MinkLoc3Dv2's truncated Smooth-AP: for each query, the smoothed average precision of its k nearest positives
    among all non-ignored items (the sigmoid of distance differences with temperature tau); loss = 1 - mean AP."""
    d = distances(e)
    B = len(d)
    eye = torch.eye(B, dtype=torch.bool, device=e.device)
    considered = (positive | negative) & ~eye
    big = torch.full_like(d, BIG)
    # the k nearest positives per query
    k = min(c.positives_per_query, B - 1)
    pos_d = torch.where(positive, d, big)
    top = pos_d.topk(k, dim=1, largest=False)
    chosen = torch.zeros_like(positive)
    chosen.scatter_(1, top.indices, top.values < BIG / 2)
    # rank of each chosen positive among all considered items, and among positives (smoothed)
    diff = d.unsqueeze(1) - d.unsqueeze(2)  # [q, i, j] = d(q, j) - d(q, i)
    sig = torch.sigmoid(-diff / c.tau)  # ~1 when j is closer than i
    not_self = (~eye).unsqueeze(0)  # [1, i, j]: j != i
    rank_all = 1 + (sig * (considered.unsqueeze(1) & not_self)).sum(dim=2)  # j considered for query q
    rank_pos = 1 + (sig * (chosen.unsqueeze(1) & not_self)).sum(dim=2)
    ap = torch.where(chosen, rank_pos / rank_all, torch.zeros_like(d)).sum(dim=1) / chosen.sum(dim=1).clamp_min(1)
    valid = chosen.any(dim=1) & negative.any(dim=1)
    loss = 1 - ap[valid]
    return _mean(loss), _stats(loss, d, positive, negative)


LOSSES: dict[str, Callable[..., tuple[Tensor, dict]]] = {
    "triplet": triplet, "hard_quadruplet": hard_quadruplet, "lazy_quadruplet": lazy_quadruplet,
    "contrastive": contrastive, "truncated_smooth_ap": truncated_smooth_ap,
}


def compute_loss(e: Tensor, positive: Tensor, negative: Tensor, config: LossConfig) -> tuple[Tensor, dict]:
    if config.name not in LOSSES:
        raise ValueError(f"unknown loss {config.name!r}; known: {', '.join(LOSSES)}")
    return LOSSES[config.name](e, positive, negative, config)


def _mean(loss: Tensor) -> Tensor:
    return loss.mean() if loss.numel() else loss.sum() * 0.0


def _stats(loss: Tensor, d: Tensor, positive: Tensor, negative: Tensor) -> dict:
    with torch.no_grad():
        return {"active": float((loss > 0).float().mean()) if loss.numel() else 0.0,
                "pos_d": float(d[positive].mean()) if positive.any() else float("nan"),
                "neg_d": float(d[negative].mean()) if negative.any() else float("nan")}
