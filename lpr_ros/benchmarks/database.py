"""`lpr bench database`: KeyframeDatabase insertion and query latency, both indexes, against brute-force numpy.

Data is trajectory-like rather than uniform noise: a vehicle drives 1 m per keyframe (10 Hz) around a 400 m square,
revisiting places; each key is a smooth function of position (random Fourier features, ~10 m length scale) plus
per-scan noise of KEY_NOISE = 0.3 x the keys' spread, which makes keys 2 m apart ~0.3 of a random pair's distance, as for
Scan Context ring keys of consecutive KITTI scans. Queries are noisy re-observations of stored places, half at the
current place (whose nearest keys are the excluded last 30 s = 300 keyframes), half at random earlier places; all
exclude the last 30 s. Insertion stats cover every add up to each size, KD-tree rebuilds included (max_ms: the
worst add). "rebuilt": the tree just rebuilt still holds the excluded 30 s, its worst phase for queries.
`agree`: the fraction of queries where the database returned the same indices as the float32 baseline.

Store rows (format version 2, warm page cache, one process per load so its RSS is its own): "save all" writes the
whole database to a new store, "save +300" appends 300 keyframes to it (the autosave path), "snapshot" is what the
worker pays for a save run on another thread, "load" is `open_database` in a fresh process (rss_mb: that process's
resident memory after it, rss_before_mb: before it; id_map_s: the detector's id -> index map built with
`keyframe(i)` calls, ids_s: with `keyframe_ids()`). "clouds" rows: keyframes with 4-8k-point clouds (float16) and
20x60 descriptors: RSS growth of a fresh process after adding them, after saving (the saved rows are then read from
memory-mapped segments) and its peak during the save; then a fresh process loads the store and reads every cloud
once (its mapped pages count in VmRSS but are the page cache's to reclaim; anon_*: the private memory, RssAnon).

Kill -9 soak (`python -m lpr_ros.benchmarks.database soak --runs 50`, for `make soak`): a child process adds
keyframes with clouds and saves, over and over; it is SIGKILLed at a random moment, the store is loaded (leftovers
and all) and opened, and must hold at least every keyframe of the child's last completed save, intact.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.database import (
    MANIFEST,
    MIN_TAIL,
    TAIL_FRACTION,
    DatabaseSchema,
    KeyframeDatabase,
    open_database,
)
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
DEFAULT_INDEX = {"ring20": "kdtree", "learned256": "scan"}  # what each kind's config uses
REPO_ROOT = Path(__file__).resolve().parents[2]
SAVE_BATCH = 300  # keyframes per "save +" row: 30 s of keyframes at 10 Hz
SOAK_SCHEMA = DatabaseSchema("fgf_net", (256,), 256, "soak")
SOAK_BATCH = 50  # keyframes the soak child adds between saves
SOAK_POINTS = 500  # points per soak keyframe cloud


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
    return rows + store_rows(kind, dbs["scan"], keys)


def run(options: BenchOptions) -> list[BenchRow]:
    sizes = (1_000, 10_000) if options.quick else (1_000, 10_000, 100_000)
    repeat = 50 if options.quick else 200
    rng = np.random.default_rng(options.seed)
    rows = [row for kind in KINDS for row in _run_kind(kind, sizes, repeat, rng)]
    return rows + cloud_rows(1_000 if options.quick else 10_000, options.seed)


# ---- the store: saves, snapshots, loads ---------------------------------------------------------------------------


def store_rows(kind: KeyKind, db: KeyframeDatabase, keys: np.ndarray, repeat: int = 5) -> list[BenchRow]:
    """Whole and incremental saves of `db` (its keys are keys[:len(db)]), snapshot cost, and fresh-process loads."""
    with tempfile.TemporaryDirectory(prefix="lpr-bench-store-") as tmp:
        path = Path(tmp) / f"{kind.label}.lprdb"
        n = len(db)
        t0 = time.perf_counter()
        db.save(path)
        rows = [BenchRow(SUITE, f"{kind.label} save all n={n}", Timing.from_seconds([time.perf_counter() - t0]),
                         {"disk_mb": round(_tree_bytes(path) / 2**20, 1), "segments": _segments(path)})]
        save_s, written = [], []
        for _ in range(repeat):
            for _ in range(SAVE_BATCH):
                _add(db, kind, keys[len(db) % len(keys)], len(db))
            before = _tree_bytes(path)
            t0 = time.perf_counter()
            db.save(path)
            save_s.append(time.perf_counter() - t0)
            written.append(_tree_bytes(path) - before)
        rows.append(BenchRow(SUITE, f"{kind.label} save +{SAVE_BATCH} n={n}", Timing.from_seconds(save_s),
                             {"written_mb": round(float(np.median(written)) / 2**20, 2), "segments": _segments(path)}))
        snap_s = []
        for _ in range(20):
            _add(db, kind, keys[len(db) % len(keys)], len(db))
            t0 = time.perf_counter()
            db.snapshot()
            snap_s.append(time.perf_counter() - t0)
        rows.append(BenchRow(SUITE, f"{kind.label} snapshot n={len(db)}", Timing.from_seconds(snap_s)))
        loads = [_child("measure-load", str(path), kind.label) for _ in range(3)]
        names = ("rss_before_mb", "rss_mb", "id_map_s", "ids_s")
        extra = {name: round(float(np.median([m[name] for m in loads])), 3) for name in names}
        rows.append(BenchRow(SUITE, f"{kind.label} load n={loads[0]['n']}", Timing.from_seconds([m["load_s"] for m in loads]),
                             extra))
    return rows


def cloud_rows(n: int, seed: int = 0) -> list[BenchRow]:
    """Memory of n keyframes with 4-8k-point clouds: in the process that adds and saves them, and after a load."""
    with tempfile.TemporaryDirectory(prefix="lpr-bench-clouds-") as tmp:
        path = Path(tmp) / "clouds.lprdb"
        built = _child("measure-clouds", str(path), str(n), str(seed))
        loaded = _child("measure-load", str(path), "clouds")
        per_kf = _tree_bytes(path) / n
    timing = Timing.from_seconds([loaded["load_s"]])
    return [
        BenchRow(SUITE, f"clouds add+save n={n}", Timing.from_seconds([built["save_s"]]),
                 {"points_mean": built["points_mean"], "disk_bytes_per_kf": round(per_kf),
                  "rss_added_mb": built["rss_added_mb"], "rss_saved_mb": built["rss_saved_mb"],
                  "save_peak_extra_mb": built["save_peak_extra_mb"]}),
        BenchRow(SUITE, f"clouds load n={n}", timing,
                 {"rss_before_mb": loaded["rss_before_mb"], "rss_mb": loaded["rss_mb"],
                  "rss_all_clouds_read_mb": loaded["rss_clouds_mb"], "anon_all_clouds_read_mb": loaded["rss_anon_clouds_mb"],
                  "cloud_read_ms": loaded["cloud_read_ms"]}),
    ]


def _child(*args: str) -> dict:
    """Run this module's `args` command in a fresh process; the JSON object it prints last."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-m", "lpr_ros.benchmarks.database", *args], cwd=REPO_ROOT, env=env,
                         capture_output=True, text=True, check=True, timeout=3600)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _rss_mb(field: str = "VmRSS") -> float:
    """This process's resident (VmRSS), peak resident (VmHWM) or private resident (RssAnon) memory, in MiB (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def _tree_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _segments(path: Path) -> int:
    return len(json.loads((path / MANIFEST).read_text())["segments"])


def _measure_load(path: str, label: str) -> dict:
    """(child) open_database's time and this fresh process's RSS after it; the cost of two id maps."""
    schema = json.loads((Path(path) / MANIFEST).read_text())["schema"]
    schema = DatabaseSchema(**schema)
    index = DEFAULT_INDEX.get(label, "kdtree")
    base = _rss_mb()
    t0 = time.perf_counter()
    db, _ = open_database(path, schema, index)
    load_s = time.perf_counter() - t0
    result = {"n": len(db), "load_s": load_s, "rss_mb": _rss_mb(), "rss_before_mb": base}
    t0 = time.perf_counter()
    {db.keyframe(i).keyframe_id: i for i in range(len(db))}
    result["id_map_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    {int(k): i for i, k in enumerate(db.keyframe_ids())}
    result["ids_s"] = time.perf_counter() - t0
    if label == "clouds":
        t0 = time.perf_counter()
        for i in range(len(db)):
            db.cloud(i)
        result["cloud_read_ms"] = (time.perf_counter() - t0) * 1e3 / max(1, len(db))
        result["rss_clouds_mb"], result["rss_anon_clouds_mb"] = _rss_mb(), _rss_mb("RssAnon")
    return result


def _measure_clouds(path: str, n: int, seed: int) -> dict:
    """(child) Add n Scan-Context-sized keyframes with 4-8k-point clouds, save them; RSS at each step."""
    rng = np.random.default_rng(seed)
    schema = KINDS[0].schema
    db = KeyframeDatabase(schema, "kdtree")
    rss0, points = _rss_mb(), 0
    for i in range(n):
        cloud = rng.uniform(-50.0, 50.0, (int(rng.integers(4000, 8001)), 3)).astype(np.float32)
        points += len(cloud)
        key = rng.random(20, dtype=np.float32)
        db.add(np.repeat(key[:, None], 60, axis=1), i * (NS // RATE_HZ), i, key=key, cloud=cloud)
    rss_added = _rss_mb()
    t0 = time.perf_counter()
    db.save(path)
    save_s = time.perf_counter() - t0
    peak = _rss_mb("VmHWM")
    db.snapshot()  # the owner adopts the written segments: the saved rows' memory is freed
    return {"save_s": save_s, "points_mean": round(points / n), "rss_added_mb": round(rss_added - rss0, 1),
            "rss_saved_mb": round(_rss_mb() - rss0, 1), "save_peak_extra_mb": round(peak - rss_added, 1)}


# ---- kill -9 during saves ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KillRun:
    """One SIGKILL of the saving child: what it had saved, what loaded after, and whether the rows were intact."""

    saved: int  # keyframes of the child's last completed save (or of the store it opened)
    loaded: int  # keyframes the store held after the kill
    mid_save: bool  # the child had started a save and not finished it
    leftovers: int  # entries of an interrupted save that open_database removed
    intact: bool  # sampled keyframes (and the newest) equal what the child added
    load_s: float


def soak_keyframe(i: int) -> tuple[np.ndarray, np.ndarray]:
    """The soak's keyframe i, the same in every process: a unit 256-d descriptor and a cloud of ~SOAK_POINTS points."""
    rng = np.random.default_rng(i)
    descriptor = rng.normal(size=256).astype(np.float32)
    return descriptor / np.linalg.norm(descriptor), rng.uniform(-80, 80, (SOAK_POINTS + i % 50, 3)).astype(np.float32)


def _save_forever(path: str) -> None:
    """(child) Open the store, then add SOAK_BATCH keyframes and save, until killed; says when each save starts and ends."""
    db, _ = open_database(path, SOAK_SCHEMA, "scan")
    print(f"opened {len(db)}", flush=True)
    while True:
        for _ in range(SOAK_BATCH):
            i = len(db)
            descriptor, cloud = soak_keyframe(i)
            db.add(descriptor, i * (NS // RATE_HZ), i, cloud=cloud)
        print("saving", flush=True)
        db.save(path)
        print(f"saved {len(db)}", flush=True)


def kill_during_saves(path: Path, runs: int, seed: int = 0, max_wait_s: float = 0.5) -> list[KillRun]:
    """SIGKILL a saving child `runs` times; after each, load and open the store at `path`.

    A quarter of the kills come at a random moment up to `max_wait_s` after the child opened the store (before its
    first save, in one, or between two); the rest at a random moment inside a save, timed from the child's own report
    of its previous save's duration, so that how many kills land mid-save does not depend on this machine's speed.
    """
    rng = np.random.default_rng(seed)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    results = []
    for _ in range(runs):
        child = subprocess.Popen([sys.executable, "-m", "lpr_ros.benchmarks.database", "save-forever", str(path)],
                                 cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, text=True)
        lines: list[str] = []
        said: queue.Queue[tuple[float, str | None]] = queue.Queue()

        def read(out: Any = child.stdout, lines: list[str] = lines, said: queue.Queue = said) -> None:
            for line in out:
                lines.append(line.strip())
                said.put((time.perf_counter(), line.strip()))
            said.put((time.perf_counter(), None))  # the child's output ended: it exited

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            _wait_for(said, "opened", path)
            if rng.random() < 0.25:
                time.sleep(float(rng.uniform(0, max_wait_s)))
            else:
                started = _wait_for(said, "saving", path)
                save_s = _wait_for(said, "saved", path) - started
                _wait_for(said, "saving", path)
                time.sleep(float(rng.uniform(0, 0.9 * save_s)))
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait()
        reader.join(timeout=10)
        saved = max(int(line.split()[1]) for line in lines if line.startswith(("saved", "opened")))
        t0 = time.perf_counter()
        # read-only, whatever the kill left (no store yet when it came before the first save ever completed)
        loaded = len(KeyframeDatabase.load(path, SOAK_SCHEMA, "scan")) if path.exists() else 0
        load_s = time.perf_counter() - t0
        leftovers = _leftovers(path)
        db, _ = open_database(path, SOAK_SCHEMA, "scan")
        if _leftovers(path):
            raise RuntimeError(f"open_database left what an interrupted save left in {path}")
        sample = [*rng.integers(0, len(db), 10).tolist(), len(db) - 1] if len(db) else []
        results.append(KillRun(saved, loaded, lines[-1] == "saving", leftovers, all(_soak_intact(db, i) for i in sample),
                               load_s))
    return results


def _wait_for(said: queue.Queue[tuple[float, str | None]], word: str, path: Path, timeout_s: float = 120.0) -> float:
    """When the saving child next said a line starting with `word`; an error naming the store if it exited first or
    did not say it in time."""
    deadline = time.perf_counter() + timeout_s
    while (left := deadline - time.perf_counter()) > 0:
        try:
            at, line = said.get(timeout=left)
        except queue.Empty:
            break
        if line is None:
            raise RuntimeError(f"the child saving {path} exited before it said '{word}'")
        if line.startswith(word):
            return at
    raise RuntimeError(f"the child saving {path} did not say '{word}' within {timeout_s:.0f} s")


def _leftovers(path: Path) -> int:
    """Entries an interrupted save left: temporary ones beside the store or in it, segments its manifest does not list."""
    beside = [p for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.") and p.name.endswith(".tmp")]
    if not (path / MANIFEST).is_file():
        return len(beside)
    listed = {e["name"] for e in json.loads((path / MANIFEST).read_text())["segments"]}
    inside = [p for p in path.iterdir() if p.name != MANIFEST and p.name not in listed]
    return len(beside) + len(inside)


def _soak_intact(db: KeyframeDatabase, i: int) -> bool:
    descriptor, cloud = soak_keyframe(i)
    kf = db.keyframe(i)
    return (kf.keyframe_id == i and kf.stamp_ns == i * (NS // RATE_HZ) and np.array_equal(db.descriptor(i), descriptor)
            and np.array_equal(db.cloud(i), cloud.astype(np.float16).astype(np.float32)))


def soak(runs: int, folder: Path | None = None, seed: int = 0) -> dict:
    """The kill -9 soak (`make soak`): `runs` kills; a summary, every figure measured."""
    tmp = Path(tempfile.mkdtemp(prefix="lpr-soak-", dir=folder))
    try:
        results = kill_during_saves(tmp / "soak.lprdb", runs, seed)
        disk_mb = _tree_bytes(tmp / "soak.lprdb") / 2**20
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    failed = [asdict(r) for r in results if r.loaded < r.saved or not r.intact]
    return {
        "runs": runs,
        "all_loaded_with_last_save": not failed,
        "failures": failed,
        "killed_mid_save": sum(r.mid_save for r in results),
        "runs_with_leftovers_removed": sum(r.leftovers > 0 for r in results),
        "final_keyframes": results[-1].loaded,
        "final_store_mb": round(disk_mb, 1),
        "load_ms_median": round(float(np.median([r.load_s for r in results])) * 1e3, 1),
    }


def main(argv: list[str] | None = None) -> int:
    """Child processes of this suite, and the kill -9 soak."""
    parser = argparse.ArgumentParser(prog="python -m lpr_ros.benchmarks.database")
    commands = parser.add_subparsers(dest="command", required=True)
    soak_cmd = commands.add_parser("soak", help="SIGKILL a saving process at random moments; the store must load each time")
    soak_cmd.add_argument("--runs", type=int, default=50)
    soak_cmd.add_argument("--dir", type=Path, default=None, help="where the temporary store goes (default: the temp dir)")
    commands.add_parser("save-forever").add_argument("path")
    load_cmd = commands.add_parser("measure-load")
    load_cmd.add_argument("path")
    load_cmd.add_argument("label")
    clouds_cmd = commands.add_parser("measure-clouds")
    for name, kind in (("path", str), ("n", int), ("seed", int)):
        clouds_cmd.add_argument(name, type=kind)
    args = parser.parse_args(argv)
    if args.command == "soak":
        summary = soak(args.runs, args.dir)
        print(json.dumps(summary))
        return 0 if summary["all_loaded_with_last_save"] else 1
    if args.command == "save-forever":
        _save_forever(args.path)
    elif args.command == "measure-load":
        print(json.dumps(_measure_load(args.path, args.label)))
    else:
        print(json.dumps(_measure_clouds(args.path, args.n, args.seed)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
