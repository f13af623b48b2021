"""Neighbour search and gathering: exact kNN, ball query, 8-octant search, index_points / gather_features.

Indices are (B, M, K) int64 into the N reference points, nearest first; equal distances among the K come lower
index first (which of several points tied at the K-th distance make the cut is not specified; pass self_index
where a point must come first among its duplicates). Small searches, and every CUDA search, are brute force in
torch, chunked so the (M, N) distance block stays small; larger CPU searches use scipy's cKDTree, which is exact
and ~10x faster than torch brute force from 1024 points on (indices carry no gradient either way). Fewer than k
reference points: the found ones repeat cyclically.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from lpr_core.errors import ConfigError
from lpr_core.nn.sampling import check_positive_int

BRUTE_FORCE_PAIRS = 1 << 16  # CPU searches with more query x reference pairs than this go to a cKDTree
CHUNK_ELEMENTS = 1 << 22  # brute force works on query chunks of at most this many (query, reference) pairs
OCTANT_MODES = ("nearest", "farthest")
OCTANT_QUERY_CHUNK = 512  # cKDTree octant search: queries per sparse pair list


def knn(query: torch.Tensor, ref: torch.Tensor, k: int, *, self_index: torch.Tensor | None = None) -> torch.Tensor:
    """(B, M, k) indices of the k nearest reference points of each query point, nearest first.
    self_index (B, M), optional: each query point's own index in ref, put first even among duplicates."""
    return knn_search(query, ref, k, self_index=self_index)[1]


def knn_search(query: torch.Tensor, ref: torch.Tensor, k: int, *,
               self_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(squared distances, indices), both (B, M, k), of the k nearest reference points, nearest first."""
    _check_clouds(query, ref)
    check_positive_int(k, "k")
    B, M, _ = query.shape
    N = ref.shape[1]
    found = min(k, N)
    q, r = query.detach(), ref.detach()
    if q.device.type == "cpu" and M * N > BRUTE_FORCE_PAIRS:
        d2, idx = _kdtree_knn(_numpy_float(q), _numpy_float(r), found)
    else:
        d2, idx = _brute_knn(q, r, found)
    d2, idx = _ties_by_index(d2, idx)
    if self_index is not None:
        d2, idx = _self_first(q, r, d2, idx, _check_self_index(self_index, B, M, N, q.device))
    if found < k:
        cycle = torch.arange(k, device=idx.device) % found
        d2, idx = d2[..., cycle], idx[..., cycle]
    return d2.to(query.dtype), idx


def ball_query(query: torch.Tensor, ref: torch.Tensor, radius: float, k: int, *,
               self_index: torch.Tensor | None = None) -> torch.Tensor:
    """(B, M, k) indices of up to k reference points within radius, nearest first, padded with the nearest one
    (PointNet++ convention; the nearest is used even when it lies outside the radius)."""
    _check_radius(radius)
    d2, idx = knn_search(query, ref, k, self_index=self_index)
    return torch.where(d2 > radius * radius, idx[..., :1], idx)


def octant_search(query: torch.Tensor, ref: torch.Tensor, radius: float, mode: str = "nearest",
                  self_index: torch.Tensor | None = None) -> torch.Tensor:
    """(B, M, 8) per query point, the nearest (or farthest) reference point within radius in each octant
    4*(dx>0) + 2*(dy>0) + (dz>0), dx = ref - query (PointSIFT cube_select); the point itself never counts and an
    empty octant gives its own index. self_index (B, M): each query point's index in ref (default: query = ref[:, :M])."""
    _check_clouds(query, ref)
    _check_radius(radius)
    if mode not in OCTANT_MODES:
        raise ConfigError(f"octant_search mode must be one of {', '.join(OCTANT_MODES)}, got {mode!r}")
    B, M, _ = query.shape
    N = ref.shape[1]
    if self_index is None:
        if M > N:
            raise ConfigError(f"octant_search needs self_index when query ({M} points) is not a prefix of ref ({N} points)")
        self_index = torch.arange(M, device=query.device).expand(B, M)
    own = _check_self_index(self_index, B, M, N, query.device)
    q, r = query.detach(), ref.detach()
    if q.device.type == "cpu" and M * N > BRUTE_FORCE_PAIRS:
        return _kdtree_octants(_numpy_float(q), _numpy_float(r), radius, mode, own)
    return _brute_octants(q, r, radius, mode, own)


def index_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of values (B, N, C) at idx (B, ...): (B, ..., C) (channels last, e.g. neighbour coordinates)."""
    B, N, C = values.shape
    offset = (torch.arange(B, device=idx.device) * N).view(B, *([1] * (idx.dim() - 1)))
    rows = values.reshape(B * N, C).index_select(0, (idx + offset).reshape(-1))  # ~4x faster than an expanded gather
    return rows.reshape(*idx.shape, C)


def gather_features(feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Channels-first features (B, C, N) at neighbour indices (B, M, K): (B, C, M, K)."""
    B, C, N = feats.shape
    offset = (torch.arange(B, device=idx.device) * N).view(B, 1, 1)
    columns = feats.transpose(0, 1).reshape(C, B * N).index_select(1, (idx + offset).reshape(-1))
    return columns.view(C, B, *idx.shape[1:]).transpose(0, 1).contiguous()


def _brute_knn(q: torch.Tensor, r: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact kNN by direct squared differences (exact zeros for coincident points) and topk, in query chunks."""
    parts_d, parts_i = [], []
    for lo, hi in _chunks(q.shape[1], r.shape[1]):
        d2 = (q[:, lo:hi, None, :] - r[:, None, :, :]).square().sum(-1)
        d, i = d2.topk(k, dim=-1, largest=False, sorted=True)
        parts_d.append(d)
        parts_i.append(i)
    return torch.cat(parts_d, dim=1), torch.cat(parts_i, dim=1)


def _kdtree_knn(q: torch.Tensor, r: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact kNN with one scipy cKDTree per batch element (CPU). Its distances are sqrt(d^2): equal d^2 stay equal."""
    workers = max(1, torch.get_num_threads())
    qn, rn = q.numpy(), r.numpy()
    M = q.shape[1]
    d2s, idxs = [], []
    for b in range(q.shape[0]):
        d, i = cKDTree(rn[b]).query(qn[b], k=k, workers=workers)
        d2s.append(np.square(d, out=d).astype(qn.dtype, copy=False).reshape(1, M, k))
        idxs.append(i.astype(np.int64, copy=False).reshape(1, M, k))
    if len(idxs) == 1:  # batch 1 (the node): no copies (fresh memory is slow to fault in)
        return torch.from_numpy(d2s[0]), torch.from_numpy(idxs[0])
    return torch.from_numpy(np.concatenate(d2s)), torch.from_numpy(np.concatenate(idxs))


def _ties_by_index(d2: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reorder the rows that hold equal distances so that those come lower index first (topk and cKDTree leave
    ties unordered); rows without ties, nearly all of them in real scans, are left alone (a sort costs).
    Rewrites the arguments in place: both are fresh results of the search."""
    tied = (d2[..., 1:] == d2[..., :-1]).any(-1)
    if not bool(tied.any()):
        return d2, idx
    sub_idx, by_index = idx[tied].sort(dim=-1)
    sub_d2, by_distance = d2[tied].gather(-1, by_index).sort(dim=-1, stable=True)
    d2[tied], idx[tied] = sub_d2, sub_idx.gather(-1, by_distance)
    return d2, idx


def _self_first(q: torch.Tensor, r: torch.Tensor, d2: torch.Tensor, idx: torch.Tensor,
                own: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move each row's own index to the front; where it was not among the found ones, drop the farthest."""
    k = idx.shape[-1]
    is_own = idx == own.unsqueeze(-1)
    drop = torch.where(is_own.any(-1), is_own.int().argmax(-1), torch.full_like(own, k - 1))
    keep = torch.arange(k, device=idx.device) != drop.unsqueeze(-1)
    B, M = own.shape
    own_d2 = (q - index_points(r, own)).square().sum(-1, keepdim=True)
    idx = torch.cat([own.unsqueeze(-1), idx[keep].reshape(B, M, k - 1)], dim=-1)
    d2 = torch.cat([own_d2, d2[keep].reshape(B, M, k - 1)], dim=-1)
    return d2, idx


def _brute_octants(q: torch.Tensor, r: torch.Tensor, radius: float, mode: str, own: torch.Tensor) -> torch.Tensor:
    """Octant search over the full (chunk x N) difference block; 8 masked arg-min/max passes."""
    M, N = q.shape[1], r.shape[1]
    out = own.unsqueeze(-1).repeat(1, 1, 8)
    ref_index = torch.arange(N, device=q.device)
    for lo, hi in _chunks(M, N):
        diff = r[:, None, :, :] - q[:, lo:hi, None, :]
        d2 = diff.square().sum(-1)
        code = (diff[..., 0] > 0).long() * 4 + (diff[..., 1] > 0).long() * 2 + (diff[..., 2] > 0).long()
        valid = (d2 <= radius * radius) & (ref_index != own[:, lo:hi, None])
        for octant in range(8):
            inside = valid & (code == octant)
            if mode == "nearest":
                best = torch.where(inside, d2, torch.full_like(d2, float("inf"))).argmin(-1)
            else:
                best = torch.where(inside, d2, torch.full_like(d2, -1.0)).argmax(-1)
            out[:, lo:hi, octant] = torch.where(inside.any(-1), best, out[:, lo:hi, octant])
    return out


def _kdtree_octants(q: torch.Tensor, r: torch.Tensor, radius: float, mode: str, own: torch.Tensor) -> torch.Tensor:
    """Octant search from cKDTree's sparse lists of pairs within radius, OCTANT_QUERY_CHUNK queries at a time (the
    arrays stay small: fresh memory is slow to fault in), reduced per (query, octant) with ufunc.at (CPU)."""
    B, M = q.shape[:2]
    N = r.shape[1]
    qn, rn, ownn = q.numpy(), r.numpy(), own.numpy()
    out = np.empty((B, M, 8), dtype=np.int64)
    r2 = np.float32(radius) ** 2 if q.dtype == torch.float32 else radius * radius
    for b in range(B):
        ref_tree = cKDTree(rn[b])
        for lo in range(0, M, OCTANT_QUERY_CHUNK):
            hi = min(lo + OCTANT_QUERY_CHUNK, M)
            qc, oc = qn[b, lo:hi], ownn[b, lo:hi]
            pairs = cKDTree(qc).sparse_distance_matrix(ref_tree, radius * (1 + 1e-6) + 1e-12, output_type="ndarray")
            i, j = pairs["i"], pairs["j"]
            diff = rn[b][j] - qc[i]
            d2 = np.einsum("pc,pc->p", diff, diff)
            keep = (d2 <= r2) & (j != oc[i])
            i, j, diff, d2 = i[keep], j[keep], diff[keep], d2[keep]
            key = i * 8 + (diff[:, 0] > 0) * 4 + (diff[:, 1] > 0) * 2 + (diff[:, 2] > 0)
            score = d2 if mode == "nearest" else -d2  # smaller is better
            best = np.full((hi - lo) * 8, np.inf, dtype=score.dtype)
            np.minimum.at(best, key, score)
            winner = score == best[key]
            chosen = np.full((hi - lo) * 8, N, dtype=np.int64)
            np.minimum.at(chosen, key[winner], j[winner])  # equal distances: the lower index, as the loop's strict test
            chosen = chosen.reshape(-1, 8)
            out[b, lo:hi] = np.where(chosen < N, chosen, oc[:, None])
    return torch.from_numpy(out)


def _numpy_float(x: torch.Tensor) -> torch.Tensor:
    """x itself when numpy and cKDTree take its dtype (float32/64), else a float32 copy (half, bfloat16)."""
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _chunks(m: int, n: int) -> list[tuple[int, int]]:
    """Query ranges whose (range x n) blocks hold at most CHUNK_ELEMENTS pairs."""
    step = max(1, CHUNK_ELEMENTS // max(n, 1))
    return [(lo, min(lo + step, m)) for lo in range(0, m, step)]


def _check_clouds(query: torch.Tensor, ref: torch.Tensor) -> None:
    if query.dim() != 3 or ref.dim() != 3 or query.shape[-1] != 3 or ref.shape[-1] != 3:
        raise ConfigError(f"query and ref must be (B, M, 3) and (B, N, 3), got {tuple(query.shape)} and {tuple(ref.shape)}")
    if query.shape[0] != ref.shape[0]:
        raise ConfigError(f"query and ref batch sizes differ: {query.shape[0]} vs {ref.shape[0]}")
    if ref.shape[1] == 0:
        raise ConfigError("ref has no points: a neighbour search needs at least one reference point")
    if query.device != ref.device:
        raise ConfigError(f"query is on {query.device} but ref on {ref.device}")


def _check_self_index(self_index: torch.Tensor, B: int, M: int, N: int, device: torch.device) -> torch.Tensor:
    if tuple(self_index.shape) != (B, M):
        raise ConfigError(f"self_index must be (B, M) = ({B}, {M}), got {tuple(self_index.shape)}")
    own = self_index.to(device=device, dtype=torch.long)
    if own.numel() and (int(own.min()) < 0 or int(own.max()) >= N):
        raise ConfigError(f"self_index values must index the {N} reference points")
    return own


def _check_radius(radius: float) -> None:
    if not radius > 0:
        raise ConfigError(f"radius must be positive, got {radius!r}")
