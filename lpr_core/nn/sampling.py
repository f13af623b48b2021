"""Point sampling: farthest point sampling (CPU for inference, batched torch for training) and random subsets.

The FPS start is the point farthest from the centroid, so the sample follows from the geometry, not from the order
the driver wrote the points in. `fps_order` also runs on a canonical (lexicographically sorted) copy of the points,
so that even exact ties (quantised coordinates, duplicates) resolve the same way whatever the input order.

Speed (2-core CPU, 4096 -> 1024): open3d's C++ FPS picks the set (~7 ms) but returns it in input order; the FPS
order is then recovered by running FPS again on the chosen m points alone (each FPS pick over all points is one of
the set and the farthest of the set, so greedy FPS on the set repeats the same picks; ~4 ms of numpy, one
matrix-vector product a pick). A Python loop over all N points costs 25-100 ms.
"""

from __future__ import annotations

import numpy as np
import torch

from lpr_core.errors import ConfigError


def fps_order(points: np.ndarray, m: int) -> np.ndarray:
    """Indices (int64, (m,)) of m farthest-point samples in FPS order, starting from the point farthest from the
    centroid; the chosen points do not depend on the input order. m >= len(points): all, then repeated to m."""
    xyz = _xyz_array(points, "points")
    n = len(xyz)
    check_positive_int(m, "m")
    canonical = np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))
    ordered = xyz[canonical]
    count = min(m, n)
    start = farthest_from_centroid(ordered)
    chosen = _open3d_fps_set(ordered, count, start)
    order = _fps_order_of_subset(ordered, chosen, start)
    if len(order) < count:  # fewer distinct positions than samples: the duplicates follow, in canonical order
        taken = np.zeros(n, dtype=bool)
        taken[order] = True
        order = np.concatenate([order, np.flatnonzero(~taken)[: count - len(order)]])
    result = canonical[order]
    return np.resize(result, m) if m > n else result


def fps_permutation(points: np.ndarray, m: int) -> np.ndarray:
    """A permutation of range(N) whose first min(m, N) entries are `fps_order(points, m)`; the rest keep their order."""
    n = len(_xyz_array(points, "points"))
    head = fps_order(points, min(m, n))
    rest = np.ones(n, dtype=bool)
    rest[head] = False
    return np.concatenate([head, np.flatnonzero(rest)])


def fps_reorder(points: np.ndarray, m: int) -> np.ndarray:
    """The N points (rows; xyz in the first 3 columns) reordered so that the first m are the FPS sample in FPS order:
    stages then take prefixes (first 1024, first 256, ...) of one FPS per scan."""
    return np.asarray(points)[fps_permutation(points, m)]


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """Batched FPS on torch (B, N, 3) -> (B, m) int64 indices, same start rule as `fps_order`; for training batches.
    Once every distinct position is taken, unchosen duplicates follow; m > N repeats the N indices."""
    if xyz.dim() != 3 or xyz.shape[-1] != 3 or xyz.shape[1] == 0:
        raise ConfigError(f"xyz must be (B, N, 3) with N >= 1, got shape {tuple(xyz.shape)}")
    check_positive_int(m, "m")
    B, N, _ = xyz.shape
    count = min(m, N)
    batch = torch.arange(B, device=xyz.device)
    with torch.no_grad():
        pts = xyz.detach()
        farthest = (pts - pts.mean(dim=1, keepdim=True)).square().sum(-1).argmax(-1)
        dist = torch.full((B, N), float("inf"), dtype=pts.dtype, device=pts.device)
        out = torch.empty((B, count), dtype=torch.long, device=pts.device)
        for i in range(count):
            out[:, i] = farthest
            d = (pts - pts[batch, farthest].unsqueeze(1)).square().sum(-1)
            dist = torch.minimum(dist, d)
            dist[batch, farthest] = -1.0  # chosen: never again, even when all that is left are its duplicates
            farthest = dist.argmax(-1)
    if m > N:
        out = out[:, torch.arange(m, device=out.device) % N]
    return out


def random_sample(n: int, m: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """m random indices into n points: distinct when m <= n, else all n (shuffled) and then random repeats."""
    check_positive_int(n, "n")
    check_positive_int(m, "m")
    perm = torch.randperm(n, generator=generator)
    if m <= n:
        return perm[:m]
    return torch.cat([perm, torch.randint(0, n, (m - n,), generator=generator)])


def farthest_from_centroid(xyz: np.ndarray) -> int:
    """Index of the point farthest from the centroid (the first such in array order): the FPS start rule."""
    return int(np.argmax(np.square(xyz - xyz.mean(axis=0)).sum(axis=1)))


def _open3d_fps_set(xyz: np.ndarray, count: int, start: int) -> np.ndarray:
    """The indices (sorted, distinct) that open3d's C++ FPS chooses; open3d returns them in input order, so each
    point carries its index in the normals channel, which is how the indices come back exactly."""
    import open3d as o3d  # deferred: a heavy import, needed only here

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    tags = np.zeros_like(xyz)
    tags[:, 0] = np.arange(len(xyz))
    cloud.normals = o3d.utility.Vector3dVector(tags)
    picked = cloud.farthest_point_down_sample(count, start)
    return np.sort(np.asarray(picked.normals)[:, 0].astype(np.int64))


def _fps_order_of_subset(xyz: np.ndarray, chosen: np.ndarray, start: int) -> np.ndarray:
    """The FPS order of the chosen indices (greedy FPS restricted to them, from `start`), as indices into xyz."""
    sub = xyz[chosen]
    sub = sub - sub.mean(axis=0)  # centred: the expanded distance |a|^2 + |b|^2 - 2 a.b loses less to rounding
    count = len(sub)
    sq = np.square(sub).sum(axis=1)
    expanded = np.empty((count, 4))  # row q . [s, |s|^2] = |s|^2 - 2 q.s = |q - s|^2 - |q|^2
    expanded[:, :3] = -2.0 * sub
    expanded[:, 3] = 1.0
    picks = np.column_stack([sub, sq])  # [s, |s|^2] per point: one matrix-vector product per pick
    best = np.full(count, np.inf)  # min over picks of |q - s|^2 - |q|^2
    row = np.empty(count)
    total = np.empty(count)
    order = np.empty(count, dtype=np.int64)
    current = int(np.searchsorted(chosen, start))
    for i in range(count):
        order[i] = current
        if i == count - 1:
            break
        np.dot(expanded, picks[current], out=row)
        np.minimum(best, row, out=best)
        best[current] = -np.inf
        np.add(best, sq, out=total)
        current = int(total.argmax())
    return chosen[order]


def _xyz_array(points: np.ndarray, name: str) -> np.ndarray:
    """The first three columns of an (N, >=3) array as float64, refusing empty or non-finite input."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3 or arr.shape[0] == 0:
        raise ConfigError(f"{name} must be an (N, 3) array with N >= 1 (extra columns allowed), got shape {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    if not np.isfinite(xyz).all():
        raise ConfigError(f"{name} contains NaN or infinite coordinates; drop them before sampling")
    return xyz


def check_positive_int(value: int, name: str) -> None:
    """Refuse a count (samples, neighbours, points) that is not a positive integer, naming it."""
    if int(value) != value or value < 1:
        raise ConfigError(f"{name} must be a positive integer, got {value!r}")
