"""`lpr bench database`: KeyframeDatabase insertion and query latency, both indexes, against brute-force numpy.

Data is trajectory-like rather than uniform noise: a vehicle drives 1 m per keyframe (10 Hz) around a 400 m square,
revisiting places; each key is a smooth function of position (random Fourier features, ~10 m length scale) plus
per-scan noise of KEY_NOISE = 0.3 x the keys' spread, which makes keys 2 m apart ~0.3 of a random pair's distance, as for
Scan Context ring keys of consecutive KITTI scans. Queries are noisy re-observations of stored places, half at the
current place (whose nearest keys are the excluded last 30 s = 300 keyframes), half at random earlier places; all
exclude the last 30 s. Insertion stats cover every add up to each size, KD-tree rebuilds included (max_ms: the
worst add). "rebuilt": the tree just rebuilt still holds the excluded 30 s, its worst phase for queries.
`agree`: the fraction of queries where the database returned the same indices as the float32 baseline.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from lpr_core.database import MIN_TAIL, TAIL_FRACTION, DatabaseSchema, KeyframeDatabase
from lpr_core.timing import Timing
from lpr_ros.benchmarks import BenchOptions, BenchRow

SUITE = "database"
RATE_HZ = 10
EXCLUSION_S = 30
NS = 1_000_000_000
KEY_NOISE = 0.3  # per-scan noise, as a fraction of the keys' spread


@dataclass(frozen=True)
class KeyKind:
    label: str
    schema: DatabaseSchema
    ks: tuple[int, ...]
    normalise: bool  # learned descriptors are unit-length


KINDS = (
    KeyKind("ring20", DatabaseSchema("scan_context", (20, 60), 20, "bench"), (10,), normalise=False),
    KeyKind("learned256", DatabaseSchema("fgf_net", (256,), 256, "bench"), (1, 25), normalise=True),
)


def trajectory_positions(rng: np.random.Generator, n: int, side_m: float = 400.0) -> np.ndarray:
    """n positions 1 m apart along a smoothly turning drive that bounces inside a side_m square."""
    heading = np.cumsum(rng.normal(scale=0.05, size=n))
    steps = np.column_stack([np.cos(heading), np.sin(heading)])
    walk = np.cumsum(steps, axis=0)
    folded = np.mod(walk, 2 * side_m)  # reflect at the walls: the drive stays in the square and revisits places
    return np.where(folded > side_m, 2 * side_m - folded, folded)


def place_keys(rng: np.random.Generator, positions: np.ndarray, dim: int, normalise: bool) -> np.ndarray:
    """Keys that vary smoothly with position (random Fourier features) plus per-scan noise."""
    features = 64
    W = rng.normal(scale=1 / 10.0, size=(2, features))
    phase = rng.uniform(0, 2 * np.pi, features)
    mixing = rng.normal(size=(features, dim)) / np.sqrt(features)
    clean = np.cos(positions @ W + phase) @ mixing
    keys = clean + KEY_NOISE * clean.std() * rng.normal(size=clean.shape)
    if normalise:
        keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    return keys.astype(np.float32)


def brute_force_query(keys: np.ndarray, stamps_ns: np.ndarray, q: np.ndarray, k: int, before_stamp_ns: int) -> np.ndarray:
    """The baseline: squared distances to every key, excluded ones set to inf, argpartition, sort the k."""
    diff = keys - q
    d2 = np.einsum("ij,ij->i", diff, diff)
    d2[stamps_ns >= before_stamp_ns] = np.inf
    top = np.argpartition(d2, k - 1)[:k]
    top = top[np.argsort(d2[top], kind="stable")]
    return top[np.isfinite(d2[top])]


def _queries(keys: np.ndarray, n: int, rng: np.random.Generator, repeat: int) -> np.ndarray:
    """Noisy re-observations of stored keys: half at the current place (its neighbours excluded), half anywhere."""
    recent = rng.integers(max(0, n - EXCLUSION_S * RATE_HZ), n, repeat // 2)
    anywhere = rng.integers(0, n, repeat - repeat // 2)
    noise = rng.normal(scale=KEY_NOISE * float(keys[:n].std()), size=(repeat, keys.shape[1]))
    return (keys[np.concatenate([recent, anywhere])] + noise).astype(np.float32)


def _query_rows(
    kind: KeyKind, dbs: dict[str, KeyframeDatabase], keys: np.ndarray, queries: np.ndarray, label: str
) -> list[BenchRow]:
    """Each database's query latency and the brute-force baseline's, over the same queries; agree = same answers."""
    n = len(next(iter(dbs.values())))
    stamps = np.arange(n, dtype=np.int64) * (NS // RATE_HZ)
    before = int(stamps[-1]) - EXCLUSION_S * NS
    rows = []
    for k in kind.ks:
        expected, brute_s = [], []
        for q in queries:
            t0 = time.perf_counter()
            expected.append(brute_force_query(keys[:n], stamps, q, k, before).tolist())
            brute_s.append(time.perf_counter() - t0)
        for index, db in dbs.items():
            db_s, agree = [], 0
            for q, want in zip(queries, expected, strict=True):
                t0 = time.perf_counter()
                matches = db.query(q, k, before)
                db_s.append(time.perf_counter() - t0)
                agree += [m.index for m in matches] == want
            extra = {"tail": n - db.indexed, "agree": agree / len(queries)}
            rows.append(BenchRow(SUITE, f"{kind.label} {index} query n={n} k={k}{label}", Timing.from_seconds(db_s), extra))
        rows.append(BenchRow(SUITE, f"{kind.label} brute numpy n={n} k={k}{label}", Timing.from_seconds(brute_s)))
    return rows


def _add(db: KeyframeDatabase, kind: KeyKind, key: np.ndarray, i: int) -> float:
    """Add keyframe i; the seconds the add took."""
    ring = kind.schema.descriptor_shape != (kind.schema.key_dim,)
    descriptor = np.repeat(key[:, None], kind.schema.descriptor_shape[-1], axis=1) if ring else key
    t0 = time.perf_counter()
    db.add(descriptor, i * (NS // RATE_HZ), i, key=key if ring else None)
    return time.perf_counter() - t0


def _run_kind(kind: KeyKind, sizes: tuple[int, ...], repeat: int, rng: np.random.Generator) -> list[BenchRow]:
    n_max = max(sizes)
    extra = max(MIN_TAIL, int(TAIL_FRACTION * n_max)) + 1  # enough further keyframes to reach one more rebuild
    keys = place_keys(rng, trajectory_positions(rng, n_max + extra), kind.schema.key_dim, kind.normalise)
    dbs = {index: KeyframeDatabase(kind.schema, index) for index in ("kdtree", "scan")}
    add_s = {index: np.empty(n_max) for index in dbs}
    rebuilds = dict.fromkeys(dbs, 0)
    rows = []
    for i in range(n_max):
        for index, db in dbs.items():
            indexed = db.indexed
            add_s[index][i] = _add(db, kind, keys[i], i)
            rebuilds[index] += db.indexed != indexed
        if i + 1 in sizes:
            for index in dbs:
                timing = Timing.from_seconds(add_s[index][: i + 1])
                extra_cols = {"max_ms": timing.max_ms, "rebuilds": rebuilds[index]}
                rows.append(BenchRow(SUITE, f"{kind.label} {index} add n={i + 1}", timing, extra_cols))
            rows += _query_rows(kind, dbs, keys, _queries(keys, i + 1, rng, repeat), "")
    # The worst phase for the tree: just after a rebuild it holds the excluded last 30 s, so queries scan instead.
    tree, n = dbs["kdtree"], n_max
    indexed = tree.indexed
    while tree.indexed == indexed:
        _add(tree, kind, keys[n], n)
        n += 1
    rows += _query_rows(kind, {"kdtree": tree}, keys, _queries(keys, n, rng, repeat), " rebuilt")
    return rows

def run(options: BenchOptions) -> list[BenchRow]:
    sizes = (1_000, 10_000) if options.quick else (1_000, 10_000, 100_000)
    repeat = 50 if options.quick else 200
    rng = np.random.default_rng(options.seed)
    return [row for kind in KINDS for row in _run_kind(kind, sizes, repeat, rng)]
