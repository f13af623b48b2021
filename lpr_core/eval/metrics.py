"""Place-recognition metrics on plain arrays (descriptors, positions, stamps): no models, no files.

- Retrieval (PointNetVLAD protocol): each query's nearest database descriptors; AR@N = the fraction of queries
  (with at least one true match in the database) whose top N contain one within `true_m`; AR@1% uses
  N = max(round(|db| / 100), 1).
- Loop closure on a sequence (LoGG3D-Net protocol): each scan's top-1 among scans older than the exclusion
  window; a true positive within tp_m, a false positive beyond fp_m, in between ignored; sweeping the descriptor
  threshold gives the PR curve and F1max (with the threshold that reaches it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.geometry import wrap_angle


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between the rows of a (N x D) and b (M x D), float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2 * a @ b.T
    return np.sqrt(np.maximum(squared, 0.0))


@dataclass(frozen=True)
class RetrievalResult:
    recall_at: np.ndarray  # recall_at[n - 1] = AR@n, n = 1..len
    recall_at_1_percent: float
    queries: int

    @property
    def ar1(self) -> float:
        return float(self.recall_at[0]) if len(self.recall_at) else float("nan")


def retrieval_recall(query: np.ndarray, query_positions: np.ndarray, database: np.ndarray, database_positions: np.ndarray,
                     true_m: float = 25.0, max_n: int = 25, distance: np.ndarray | None = None) -> RetrievalResult:
    """AR@1..max_n and AR@1% of query descriptors against a database (positions in one frame).
    `distance` (Q x M) replaces the L2 descriptor distance (e.g. Scan Context's)."""
    d = pairwise_distances(query, database) if distance is None else np.asarray(distance, np.float64)
    truth = cKDTree(np.asarray(database_positions))
    one_percent = max(round(len(database) / 100), 1)
    n = min(max(max_n, one_percent), len(database))
    order = np.argsort(d, axis=1, kind="stable")[:, :n]
    hits = np.zeros(n)
    hit_1pct = 0
    counted = 0
    for q in range(len(d)):
        true = set(truth.query_ball_point(query_positions[q], true_m))
        if not true:
            continue
        counted += 1
        ranks = [r for r, j in enumerate(order[q]) if j in true]
        if ranks:
            hits[ranks[0]:] += 1
            hit_1pct += ranks[0] < one_percent
    recall = hits[:max_n] / max(counted, 1)
    return RetrievalResult(recall, hit_1pct / max(counted, 1), counted)


@dataclass(frozen=True)
class LoopClosureResult:
    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray
    f1_max: float
    threshold_at_f1_max: float
    revisits: int  # queries that have a true revisit (the recall's denominator)
    recall_at_1: float  # of those, how many have a true top-1 match (at any threshold)
    reverse_revisits: int = 0  # revisits driven the other way (> 90 degrees from the nearest earlier visit); needs yaw
    reverse_recall_at_1: float | None = None  # of those, how many have a true top-1 match (None: none, or no yaw)
    separation: float | None = None  # P(a true top-1 is nearer than a false one): 1 a threshold separates them, 0.5
    # chance, below 0.5 the false matches are the nearer ones (None: no true or no false top-1)


def loop_closure_pr(descriptors: np.ndarray, positions: np.ndarray, stamps_ns: np.ndarray, exclusion_window_s: float = 30.0,
                    tp_m: float = 3.0, fp_m: float = 20.0, distance: np.ndarray | None = None,
                    yaw: np.ndarray | None = None, no_match: float = np.inf) -> LoopClosureResult:
    """PR curve and F1max of top-1 loop closure on one sequence (LoGG3D-Net protocol).
    `distance` (N x N) replaces the L2 descriptor distance. With `yaw` (rad, per scan), revisits whose nearest
    earlier visit faced more than 90 degrees the other way are also scored on their own (reverse revisits); a top-1
    at distance no_match or beyond (MapClosures' mark of a scan without a candidate) is no match there."""
    stamps_s = np.asarray(stamps_ns, np.float64) * 1e-9
    positions = np.asarray(positions, np.float64)
    d = pairwise_distances(descriptors, descriptors) if distance is None else np.asarray(distance, np.float64)
    n = len(stamps_s)
    best_d, best_j = np.full(n, np.inf), np.full(n, -1)
    revisit, reverse = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    tree = cKDTree(positions)
    for i in range(n):
        older = np.flatnonzero(stamps_s < stamps_s[i] - exclusion_window_s)
        if len(older) == 0:
            continue
        j = older[np.argmin(d[i, older])]
        best_d[i], best_j[i] = d[i, j], j
        visits = [k for k in tree.query_ball_point(positions[i], tp_m) if stamps_s[k] < stamps_s[i] - exclusion_window_s]
        revisit[i] = bool(visits)
        if visits and yaw is not None:
            nearest = min(visits, key=lambda k: float(np.linalg.norm(positions[k] - positions[i])))
            reverse[i] = abs(wrap_angle(yaw[i] - yaw[nearest])) > np.pi / 2
    has = best_j >= 0
    gap = np.full(n, np.inf)
    gap[has] = np.linalg.norm(positions[has] - positions[best_j[has]], axis=1)
    true_match, false_match = has & (gap <= tp_m), has & (gap > fp_m)
    separation = top1_separation(best_d[true_match], best_d[false_match])
    thresholds = np.unique(best_d[has]) if has.any() else np.zeros(0)
    precision, recall = [], []
    for t in thresholds:
        reported = has & (best_d <= t)
        tp, fp = int((reported & true_match).sum()), int((reported & false_match).sum())
        precision.append(tp / (tp + fp) if tp + fp else 1.0)
        recall.append(tp / max(int(revisit.sum()), 1))
    p, r = np.array(precision), np.array(recall)
    f1 = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    best = int(np.argmax(f1)) if len(f1) else -1
    return LoopClosureResult(p, r, thresholds, float(f1[best]) if best >= 0 else 0.0,
                             float(thresholds[best]) if best >= 0 else float("nan"), int(revisit.sum()),
                             float((true_match & revisit).sum() / max(int(revisit.sum()), 1)), int(reverse.sum()),
                             float((true_match & reverse & (best_d < no_match)).sum() / reverse.sum()) if reverse.any() else None,
                             separation)


def top1_separation(true_d: np.ndarray, false_d: np.ndarray) -> float | None:
    """The probability that a true top-1 match lies nearer than a false one (ties count half; the ROC AUC of the
    distance as a loop detector): how well any distance threshold can tell them apart."""
    if len(true_d) == 0 or len(false_d) == 0:
        return None
    false_sorted = np.sort(false_d)
    above = len(false_sorted) - np.searchsorted(false_sorted, true_d, side="right")
    ties = np.searchsorted(false_sorted, true_d, side="right") - np.searchsorted(false_sorted, true_d, side="left")
    return float((above + 0.5 * ties).sum() / (len(true_d) * len(false_d)))
