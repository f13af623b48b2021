"""KeyframeDatabase: exact k-nearest search under the stamp exclusion across sessions, keyframe clouds, and a store
whose saves are incremental, run beside adds and queries, survive kill -9 and fail safely; v1 files still load."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from lpr_core.database import (
    COMPACT_FANOUT,
    MANIFEST,
    CorruptDatabaseError,
    DatabaseSchema,
    KeyframeDatabase,
    SchemaMismatchError,
    open_database,
)
from lpr_core.errors import ConfigError, DatabaseError
from lpr_core.geometry import yaw_pose
from lpr_ros.benchmarks.database import kill_during_saves

REPO_ROOT = Path(__file__).resolve().parents[1]
RING = DatabaseSchema("scan_context", (20, 60), 20, "pre-h1")  # ring key indexed, 20 x 60 descriptor re-ranked
LEARNED = DatabaseSchema("fgf_net", (256,), 256, "pre-h2")  # the key is the descriptor
S = 1_000_000_000  # ns per second


class Recorder:
    """The test's own copy of what was added, for a brute-force answer independent of the database."""

    def __init__(self, db: KeyframeDatabase) -> None:
        self.db, self.keys, self.stamps, self.sessions = db, [], [], []

    def add(self, key: np.ndarray, stamp_ns: int, keyframe_id: int, pose: np.ndarray | None = None,
            cloud: np.ndarray | None = None) -> None:
        key = key.astype(np.float32)
        ring = self.db.schema == RING  # Scan Context: ring key plus a 20 x 60 descriptor; learned: the key is the descriptor
        descriptor = np.repeat(key[:, None], 60, axis=1) if ring else key
        self.db.add(descriptor, stamp_ns, keyframe_id, pose=pose, key=key if ring else None, cloud=cloud)
        self.keys.append(key)
        self.stamps.append(stamp_ns)
        self.sessions.append(self.db.session)

    def brute_force(self, q: np.ndarray, k: int, before_stamp_ns: int | None, query_stamp_ns: int | None = None):
        """The rule, row by row: current session before `before`; earlier sessions outside [before, query]."""
        keys = np.array(self.keys, np.float32).reshape(len(self.keys), self.db.schema.key_dim)
        stamps, sessions = np.array(self.stamps, np.int64), np.array(self.sessions, np.int64)
        if before_stamp_ns is None:
            eligible = np.ones(len(keys), dtype=bool)
        else:
            in_window = (stamps >= before_stamp_ns) & (stamps <= (-np.inf if query_stamp_ns is None else query_stamp_ns))
            eligible = np.where(sessions == self.db.session, stamps < before_stamp_ns, ~in_window)
        rows = np.flatnonzero(eligible)
        d = np.linalg.norm(keys[rows].astype(np.float64) - q.astype(np.float32).astype(np.float64), axis=1)
        order = np.lexsort((rows, d))[:k]
        return rows[order], d[order]

    def check(self, q: np.ndarray, k: int, before_stamp_ns: int | None, query_stamp_ns: int | None = None) -> list:
        matches = self.db.query(q, k, before_stamp_ns, query_stamp_ns)
        rows, d = self.brute_force(q, k, before_stamp_ns, query_stamp_ns)
        assert [m.index for m in matches] == rows.tolist()
        np.testing.assert_allclose([m.key_distance for m in matches], d, rtol=1e-12)
        assert [m.stamp_ns for m in matches] == [self.stamps[i] for i in rows]
        return matches


def trajectory_keys(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """Keys drifting smoothly (a random walk, like a vehicle's descriptors), so the nearest keys are the recent ones."""
    return np.cumsum(rng.normal(scale=0.05, size=(n, dim)), axis=0) + rng.normal(scale=0.01, size=(n, dim))


def tree(path: Path) -> dict[str, bytes]:
    """Every file under `path` (or the file itself) by relative name, with its bytes: to compare a store before/after."""
    if path.is_file():
        return {".": path.read_bytes()}
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def manifest(path: Path) -> dict:
    return json.loads((path / MANIFEST).read_text())


def write_v1_file(path: Path, db: KeyframeDatabase) -> None:
    """A format-version-1 database file as the single-file releases wrote it (arrays + JSON header, sha256 over them)."""
    n, kfs = len(db), [db.keyframe(i) for i in range(len(db))]
    arrays = {
        "keys": np.array([db.key(i) for i in range(n)], np.float32).reshape(n, db.schema.key_dim),
        "descriptors": db.descriptors(range(n)),
        "keyframe_ids": np.array([kf.keyframe_id for kf in kfs], np.int64),
        "stamps_ns": np.array([kf.stamp_ns for kf in kfs], np.int64),
        "poses": np.array([np.full((4, 4), np.nan) if kf.pose is None else kf.pose for kf in kfs], np.float64).reshape(n, 4, 4),
        "sessions": np.array([kf.session for kf in kfs], np.int64),
    }
    digest = hashlib.sha256()
    for name in sorted(arrays):
        digest.update(f"{name}:{arrays[name].dtype.str}:{arrays[name].shape};".encode())
        digest.update(arrays[name].tobytes())
    header = {"format": "lpr_ros keyframe database", "format_version": 1, "schema": asdict(db.schema), "count": n,
              "sha256": digest.hexdigest()}
    with open(path, "wb") as f:
        np.savez(f, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(), np.uint8), **arrays)


def cloud_of(i: int) -> np.ndarray:
    """Keyframe i's test cloud: a few hundred points up to 120 m from the sensor."""
    return np.random.default_rng(1000 + i).uniform(-120, 120, (300 + i % 17, 3)).astype(np.float32)


def aside_of(message: str) -> Path:
    return Path(message.split("moved it to ")[1].split(" and started")[0])


@pytest.mark.parametrize("index", ["kdtree", "scan"])
@pytest.mark.parametrize("schema", [RING, LEARNED], ids=["ring_key", "learned"])
@pytest.mark.parametrize("stamps", ["increasing", "shuffled", "replayed_after_load", "shuffled_after_load"])
def test_query_equals_brute_force_across_rebuilds_and_tail(schema: DatabaseSchema, index: str, stamps: str, tmp_path: Path):
    rng = np.random.default_rng(7)
    n, reload_at = 2500, 1200
    keys = trajectory_keys(rng, n, schema.key_dim)
    stamp_ns = np.arange(n) * S // 10  # 10 Hz
    if stamps == "shuffled":  # out-of-order stamps: the exclusion is no longer a prefix of the insertion order
        stamp_ns = rng.permutation(stamp_ns)
    if stamps.endswith("after_load"):  # a second session replays the same bag: stamps start again
        stamp_ns[reload_at:] = stamp_ns[: n - reload_at]
    if stamps == "shuffled_after_load":
        stamp_ns[reload_at:] = rng.permutation(stamp_ns[reload_at:])
    rec = Recorder(KeyframeDatabase(schema, index))
    seen_tail, seen_rebuilds = False, set()
    for i in range(n):
        if stamps.endswith("after_load") and i == reload_at:
            rec.db.save(tmp_path / "db.npz")
            rec.db = KeyframeDatabase.load(tmp_path / "db.npz", schema, index)
        rec.add(keys[i], int(stamp_ns[i]), i)
        if i % 9:
            continue
        seen_tail |= 0 < rec.db.indexed < len(rec.db)
        seen_rebuilds.add(rec.db.indexed)
        q = keys[rng.integers(0, i + 1)] + rng.normal(scale=0.02, size=schema.key_dim)
        # no exclusion, the usual last 30 s, the last few keyframes only (a few excluded in the tree), anywhere
        windows = [30 * S, int(rng.integers(0, 10)) * S // 10, int(rng.integers(-n, n)) * S // 10]
        before = rng.choice([None, *(int(stamp_ns[i]) - w for w in windows)])
        rec.check(q, int(rng.integers(1, 41)), before)
    if index == "kdtree":
        assert seen_tail and len(seen_rebuilds) > 5  # the queries ran against both the tree and an unindexed tail
    else:
        assert seen_rebuilds == {0}


def test_before_stamp_excludes_recent_keyframes_exactly() -> None:
    rng = np.random.default_rng(1)
    rec = Recorder(KeyframeDatabase(RING))
    keys = trajectory_keys(rng, 1000, 20)
    for i, key in enumerate(keys):
        rec.add(key, i * S // 10, i)
    before = 600 * S // 10  # keyframe 600 is stamped exactly at the bound: excluded (strictly before)
    matches = rec.check(keys[600], 10, before)
    assert len(matches) == 10 and all(m.stamp_ns < before for m in matches)
    assert matches[0].index != 600
    assert rec.db.query(keys[600], 1, before + 1)[0].index == 600  # once the bound passes it, it is the nearest


def test_k_larger_than_eligible_count_returns_all_eligible_nearest_first() -> None:
    rng = np.random.default_rng(2)
    rec = Recorder(KeyframeDatabase(LEARNED))
    for i, key in enumerate(rng.normal(size=(40, 256))):
        rec.add(key, i * S, i)
    matches = rec.check(rng.normal(size=256), 25, before_stamp_ns=4 * S)  # nearest first, as brute force orders them
    assert sorted(m.keyframe_id for m in matches) == [0, 1, 2, 3]


def test_empty_database_and_all_excluded_return_no_matches() -> None:
    db = KeyframeDatabase(RING)
    assert len(db) == 0 and db.query(np.zeros(20), 10) == []
    db.add(np.ones((20, 60)), 5 * S, 0, key=np.ones(20))
    assert db.query(np.zeros(20), 10, before_stamp_ns=5 * S) == []
    assert [m.keyframe_id for m in db.query(np.zeros(20), 10)] == [0]


def test_save_load_round_trip_keeps_keyframes_and_answers(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    db = KeyframeDatabase(RING)
    descriptors = rng.random((700, 20, 60)).astype(np.float32)
    for i, d in enumerate(descriptors):
        pose = yaw_pose(i, 2.0, 0.0, 0.1 * i) if i % 2 else None  # odd keyframes have a known pose
        db.add(d, 1_700_000_000 * S + i * S // 10, 1000 + i, pose=pose, key=d.mean(axis=1))
    queries = rng.random((20, 20))
    path = tmp_path / "db.npz"
    db.save(path)
    loaded = KeyframeDatabase.load(path, RING)
    assert len(loaded) == 700 and loaded.schema == RING
    assert loaded.next_keyframe_id() == 1700 and KeyframeDatabase(RING).next_keyframe_id() == 0  # ids go on after the file's
    np.testing.assert_array_equal(loaded.descriptors(range(700)), descriptors)
    np.testing.assert_array_equal(loaded.descriptor(123), descriptors[123])
    np.testing.assert_array_equal(loaded.key(5), descriptors[5].mean(axis=1))
    for i in (0, 1, 699):
        kf, original = loaded.keyframe(i), db.keyframe(i)
        assert (kf.keyframe_id, kf.stamp_ns, kf.session) == (1000 + i, original.stamp_ns, 0)
        assert (kf.pose is None) == (i % 2 == 0)
        if kf.pose is not None:
            np.testing.assert_array_equal(kf.pose, yaw_pose(i, 2.0, 0.0, 0.1 * i))
    for q in queries:
        assert loaded.query(q, 10) == db.query(q, 10)


def test_loaded_keyframes_are_earlier_sessions_and_always_eligible(tmp_path: Path) -> None:
    """A second drive (a replayed bag: the same stamps) finds loops against the first at once."""
    rng = np.random.default_rng(4)
    keys = trajectory_keys(rng, 800, 20)
    first = Recorder(KeyframeDatabase(RING))
    for i, key in enumerate(keys):
        first.add(key, i * S // 10, i)
    path = tmp_path / "db.npz"
    first.db.save(path)

    rec = Recorder(KeyframeDatabase.load(path, RING))
    rec.keys, rec.stamps, rec.sessions = list(first.keys), list(first.stamps), list(first.sessions)
    assert rec.db.session == 1
    for i, key in enumerate(keys[:500]):  # the same route again, same stamps
        stamp = i * S // 10
        matches = rec.check(key, 5, before_stamp_ns=stamp - 30 * S)
        assert matches[0].index == i and rec.db.keyframe(i).session == 0  # the first drive's keyframe at this place
        assert all(rec.db.keyframe(m.index).session == 0 or m.stamp_ns < stamp - 30 * S for m in matches)
        rec.add(key + rng.normal(scale=0.01, size=20), stamp, i)
    for q in keys[rng.integers(0, 800, 50)]:
        rec.check(q, 15, before_stamp_ns=int(rng.integers(0, 80 * S)))

    rec.db.save(path)
    again = KeyframeDatabase.load(path, RING)
    assert again.session == 2 and len(again) == 1300
    assert {again.keyframe(i).session for i in range(len(again))} == {0, 1}


def test_exclusion_window_applies_to_earlier_sessions_by_stamp_exactly(tmp_path: Path) -> None:
    """Three sessions: a saved drive, a restart a second later, then a clock jumped back into the first drive's stamps."""
    for schema, index in [(RING, "kdtree"), (RING, "scan"), (LEARNED, "kdtree"), (LEARNED, "scan")]:
        rng = np.random.default_rng(11)
        keys = trajectory_keys(rng, 1000, schema.key_dim)
        rec = Recorder(KeyframeDatabase(schema, index))
        stamps = {0: 100 * S + np.arange(1000) * S // 10}  # session 0: 100 s of drive
        stamps[1] = stamps[0][-1] + S + np.arange(900) * S // 10  # a restart one second after the save
        stamps[2] = 120 * S + np.arange(700) * S // 10  # the clock jumped back: stamps inside session 0's again
        for session in (0, 1, 2):
            if session == 1:
                rec.db.save(tmp_path / f"{index}{schema.model}.lprdb")
                rec.db = KeyframeDatabase.load(tmp_path / f"{index}{schema.model}.lprdb", schema, index)
            if session == 2:
                assert rec.db.start_new_session() == 2 == rec.db.session
            for i, stamp in enumerate(stamps[session]):
                stamp = int(stamp)
                key = keys[i % 1000] + rng.normal(scale=0.01, size=schema.key_dim)  # the same places again
                if i % 19 == 0:
                    windows = [(stamp - 30 * S, stamp), (stamp - 30 * S, None), (stamp - int(rng.integers(0, 5)) * S, stamp),
                               (stamp - int(rng.integers(0, 200)) * S, stamp + int(rng.integers(0, 100)) * S)]
                    for before, query in windows:
                        rec.check(key, int(rng.integers(1, 30)), before, query)
                rec.add(key, stamp, len(rec.keys))
        assert rec.db.indexed > 0 if index == "kdtree" else rec.db.indexed == 0
        assert {rec.db.keyframe(i).session for i in range(len(rec.db))} == {0, 1, 2}


def test_a_restart_a_second_after_saving_does_not_match_its_own_last_keyframes(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    keys = trajectory_keys(rng, 600, 20)
    db = KeyframeDatabase(RING)
    for i, key in enumerate(keys):
        db.add(np.repeat(key[:, None], 60, axis=1).astype(np.float32), i * S // 10, i, key=key)
    db.save(tmp_path / "db.lprdb")
    db = KeyframeDatabase.load(tmp_path / "db.lprdb", RING)
    stamp = 599 * S // 10 + S  # the robot has not moved: it sees the last keyframe's place one second later
    assert db.query(keys[-1], 1, stamp - 30 * S)[0].index == 599  # earlier sessions always eligible: a false loop
    matches = db.query(keys[-1], 5, stamp - 30 * S, stamp)
    assert len(matches) == 5 and all(m.stamp_ns < stamp - 30 * S for m in matches)
    replayed = db.query(keys[-1], 1, 10 * S, 20 * S)  # an earlier keyframe stamped after the query stays eligible
    assert replayed[0].index == 599


def test_keyframe_clouds_round_trip_at_float16_precision(tmp_path: Path) -> None:
    db = KeyframeDatabase(LEARNED, "scan")
    rng = np.random.default_rng(13)
    clouds = [cloud_of(i) for i in range(40)] + [None, np.zeros((0, 3), np.float32), np.array([[50.0, -49.99, 0.004]])]
    for i, cloud in enumerate(clouds):
        db.add(rng.normal(size=256), i, i, cloud=cloud)

    def check(d: KeyframeDatabase) -> None:
        for i, cloud in enumerate(clouds):
            got = d.cloud(i)
            if cloud is None:
                assert got is None
                continue
            assert got.dtype == np.float32 and got.shape == cloud.shape
            error = np.abs(got - cloud)
            assert (error <= np.abs(cloud) * 2**-11 + 2**-25).all()  # float16: half a unit in the last place
            assert error[np.abs(cloud) < 64].max(initial=0) <= 0.0157 and error.max(initial=0) <= 0.0313  # 1.6 cm / 3.1 cm

    check(db)
    before = [db.cloud(i) for i in range(len(clouds))]
    db.save(tmp_path / "db.lprdb")
    db.add(rng.normal(size=256), 99, 99)  # the owner now reads the saved clouds from the store's segments
    loaded = KeyframeDatabase.load(tmp_path / "db.lprdb", LEARNED)
    for d in (db, loaded):
        check(d)
        for i, cloud in enumerate(before):
            np.testing.assert_array_equal(d.cloud(i), cloud) if cloud is not None else None
    assert db.cloud(len(clouds)) is None
    assert manifest(tmp_path / "db.lprdb")["points"] == sum(len(c) for c in clouds if c is not None)


def test_a_real_scan_keeps_its_points_within_3_cm_at_float16(real_data: Path, tmp_path: Path) -> None:
    scan = np.fromfile(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin", np.float32).reshape(-1, 4)[:, :3]
    scan = scan[np.abs(scan).max(axis=1) < 128]
    db = KeyframeDatabase(RING)
    db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20), cloud=scan)
    db.save(tmp_path / "db.lprdb")
    stored = KeyframeDatabase.load(tmp_path / "db.lprdb", RING).cloud(0)
    assert len(stored) == len(scan) > 100_000
    error = np.linalg.norm(stored - scan, axis=1)
    assert error.max() <= 0.0313 * np.sqrt(3) and np.percentile(error, 50) < 0.01


def test_a_save_writes_only_the_keyframes_added_since_the_last(tmp_path: Path) -> None:
    path = tmp_path / "db.lprdb"
    rng = np.random.default_rng(14)
    db = KeyframeDatabase(LEARNED, "scan")
    for i in range(1000):
        db.add(rng.normal(size=256), i, i, cloud=cloud_of(i))
    db.save(path)
    first = tree(path)
    inodes = {f: (path / f).stat().st_ino for f in first}
    assert manifest(path)["count"] == 1000 and len(manifest(path)["segments"]) == 1
    for i in range(1000, 1100):
        db.add(rng.normal(size=256), i, i, cloud=cloud_of(i))
    db.save(path)
    second = tree(path)
    new = sorted(set(second) - set(first))
    assert {f.split("/")[0] for f in new} == {manifest(path)["segments"][1]["name"]} and len(new) == 8  # one segment, 8 arrays
    for f in set(first) - {MANIFEST}:  # every earlier segment file untouched: the same bytes, never rewritten
        assert second[f] == first[f] and (path / f).stat().st_ino == inodes[f]
    written, whole = sum(len(second[f]) for f in new), sum(len(b) for b in second.values())
    assert written < 0.12 * whole  # 100 of 1100 keyframes
    assert (manifest(path)["segments"][1]["first"], manifest(path)["segments"][1]["count"]) == (1000, 100)
    db.save(path)
    assert tree(path) == second  # nothing new: nothing written
    loaded = KeyframeDatabase.load(path, LEARNED)
    assert len(loaded) == 1100
    np.testing.assert_array_equal(loaded.descriptors(range(1100)), db.descriptors(range(1100)))


def test_small_segments_are_merged_and_the_store_keeps_every_keyframe(tmp_path: Path) -> None:
    path = tmp_path / "db.lprdb"
    rng = np.random.default_rng(15)
    db = KeyframeDatabase(LEARNED, "scan")
    counts = []
    for _ in range(64):
        for _ in range(10):
            db.add(rng.normal(size=256), len(db), len(db), cloud=cloud_of(len(db)))
        db.save(path)
        counts.append([seg["count"] for seg in manifest(path)["segments"]])
        on_disk = sorted(p.name for p in path.iterdir() if p.name != MANIFEST)
        assert on_disk == sorted(seg["name"] for seg in manifest(path)["segments"])  # merged segments are removed
    assert counts[COMPACT_FANOUT - 2] == [10] * 7 and counts[COMPACT_FANOUT - 1] == [80]  # 8 of tier 8-63 merge
    assert counts[62] == [80] * 7 + [10] * 7 and counts[63] == [640]  # and 8 of tier 64-511
    loaded = KeyframeDatabase.load(path, LEARNED)
    np.testing.assert_array_equal(loaded.descriptors(range(640)), db.descriptors(range(640)))
    for i in (0, 79, 80, 639):
        np.testing.assert_array_equal(loaded.cloud(i), db.cloud(i))


def test_a_snapshot_written_on_another_thread_holds_exactly_what_it_saw(tmp_path: Path) -> None:
    path = tmp_path / "db.lprdb"
    rng = np.random.default_rng(16)
    keys = rng.normal(size=(6000, 256)).astype(np.float32)
    rec = Recorder(KeyframeDatabase(LEARNED, "scan"))

    def add() -> int:
        i = len(rec.keys)
        rec.add(keys[i], i * S // 10, i, cloud=cloud_of(i))
        return i

    counts = []
    for _ in range(6):
        for _ in range(400):
            add()
        snap = rec.db.snapshot()
        counts.append(len(snap))
        for _ in range(50):  # adds after the snapshot, before and while it is written
            add()
        writer = threading.Thread(target=rec.db.write_snapshot, args=(snap, path))
        writer.start()
        while writer.is_alive():
            i = add()
            rec.check(keys[rng.integers(0, i + 1)], 5, i * S // 10 - 3 * S)
        writer.join()
        loaded = KeyframeDatabase.load(path, LEARNED)
        assert len(loaded) == len(snap) < len(rec.db)
        for j in [0, len(snap) // 2, len(snap) - 1]:
            np.testing.assert_array_equal(loaded.descriptor(j), keys[j])
            np.testing.assert_array_equal(loaded.cloud(j), cloud_of(j).astype(np.float16).astype(np.float32))
    assert counts == sorted(counts) and len(set(counts)) == 6
    for j in range(len(rec.db)):  # saved rows read back from the adopted segments, the rest from memory
        np.testing.assert_array_equal(rec.db.cloud(j), cloud_of(j).astype(np.float16).astype(np.float32))
    np.testing.assert_array_equal(rec.db.descriptors(range(len(rec.db))), keys[: len(rec.db)])
    rec.db.save(path)
    rec.db.write_snapshot(snap, path)  # an older snapshot written late: the store already holds it, nothing is lost
    assert len(KeyframeDatabase.load(path, LEARNED)) == len(rec.db) > len(snap)
    with pytest.raises(DatabaseError, match="only be written by the database it was taken of"):
        KeyframeDatabase(LEARNED).write_snapshot(snap, tmp_path / "other.lprdb")


def test_a_store_rewritten_by_another_database_is_written_whole_not_appended_to(tmp_path: Path) -> None:
    path = tmp_path / "db.lprdb"
    a = KeyframeDatabase(LEARNED, "scan")
    for i in range(30):
        a.add(np.full(256, i), i, i)
    a.save(path)
    b = KeyframeDatabase.load(path, LEARNED, "scan")
    for i in range(30, 60):
        b.add(np.full(256, -i), i, i)
    b.save(path)  # the store is no longer as `a` left it
    a.add(np.full(256, 30), 30, 30)
    a.save(path)  # so `a` writes all of its keyframes: the last writer's database, not a mix
    loaded = KeyframeDatabase.load(path, LEARNED)
    np.testing.assert_array_equal(loaded.descriptors(range(31)), a.descriptors(range(31)))
    assert len(loaded) == 31 and len(list(path.glob("seg-*"))) == 1
    a.save(tmp_path / "copy.lprdb")  # another path: written whole, and both stay appendable
    a.add(np.full(256, 31), 31, 31)
    a.save(path)
    a.save(tmp_path / "copy.lprdb")
    assert len(manifest(path)["segments"]) == len(manifest(tmp_path / "copy.lprdb")["segments"]) == 2
    assert len(KeyframeDatabase.load(tmp_path / "copy.lprdb", LEARNED)) == 32 == len(KeyframeDatabase.load(path, LEARNED))


SAVE_UNDER_FILE_SIZE_LIMIT = """
import resource, signal, sys
import numpy as np
from lpr_core.database import DatabaseSchema, KeyframeDatabase
from lpr_core.errors import DatabaseError

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG, as on a full quota
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
db = KeyframeDatabase.load(sys.argv[1], DatabaseSchema("scan_context", (20, 60), 20, "pre-h1"))
for i in range(300):
    db.add(np.full((20, 60), i, np.float32), 10 + i, 10 + i, key=np.full(20, i, np.float32), cloud=np.ones((2000, 3)))
try:
    db.save(sys.argv[1])
except DatabaseError as exc:
    print(exc)
    sys.exit(0)
sys.exit("save succeeded despite the file size limit")
"""


@pytest.mark.parametrize("existing", ["store", "v1 file"])
def test_failed_save_leaves_previous_database_intact(tmp_path: Path, existing: str) -> None:
    path = tmp_path / "db.npz"
    old = KeyframeDatabase(RING)
    old.add(np.ones((20, 60)), 1, 7, key=np.ones(20))
    old.save(path) if existing == "store" else write_v1_file(path, old)
    before = tree(path)
    proc = subprocess.run(  # 300 keyframes with clouds (~5 MB) cannot be written under a 1 MB file size limit
        [sys.executable, "-c", SAVE_UNDER_FILE_SIZE_LIMIT, str(path), str(2**20)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"could not save keyframe database {path}" in proc.stdout and "File too large" in proc.stdout
    assert tree(path) == before
    assert [p.name for p in tmp_path.iterdir()] == ["db.npz"]  # no temporary file, segment or backup left behind
    assert KeyframeDatabase.load(path, RING).keyframe(0).keyframe_id == 7


def test_database_of_another_model_or_preprocessing_is_refused_naming_both(tmp_path: Path) -> None:
    path = tmp_path / "db.lprdb"
    db = KeyframeDatabase(RING)
    db.add(np.ones((20, 60)), 1, 0, key=np.ones(20))
    db.save(path)
    write_v1_file(tmp_path / "v1.npz", db)
    before = tree(tmp_path)
    for p in (path, tmp_path / "v1.npz"):
        with pytest.raises(SchemaMismatchError) as err:
            KeyframeDatabase.load(p, LEARNED)
        message = str(err.value)
        assert f"database {p} was built by model scan_context with preprocessing hash pre-h1" in message
        assert "this node runs model fgf_net with preprocessing hash pre-h2" in message
        with pytest.raises(SchemaMismatchError, match=r"pre-h1 .*; this node runs model scan_context with preprocessing hash h9"):
            open_database(p, DatabaseSchema("scan_context", (20, 60), 20, "h9"))
    assert tree(tmp_path) == before  # nothing moved or rewritten


def test_newer_format_version_is_refused_not_treated_as_corrupt(tmp_path: Path) -> None:
    store = tmp_path / "db.lprdb"
    KeyframeDatabase(LEARNED).save(store)
    newer = manifest(store) | {"format_version": 99}
    (store / MANIFEST).write_text(json.dumps(newer))
    v1 = tmp_path / "db.npz"
    write_v1_file(v1, KeyframeDatabase(LEARNED))
    with np.load(v1) as z:
        members = {name: z[name] for name in z.files}
    header = json.loads(members["header"].tobytes())
    members["header"] = np.frombuffer(json.dumps(header | {"format_version": 99}).encode(), np.uint8)
    with open(v1, "wb") as f:
        np.savez(f, **members)
    before = tree(tmp_path)
    for path in (store, v1):
        with pytest.raises(SchemaMismatchError, match=r"format version 99; this build reads version 1 \(a single file\) and 2"):
            open_database(path, LEARNED)
    with pytest.raises(SchemaMismatchError, match="format version 99"):
        KeyframeDatabase(LEARNED).save(store)  # a newer build's store is not overwritten either
    assert tree(tmp_path) == before


def test_a_v1_file_loads_and_the_next_save_converts_it_keeping_a_backup(tmp_path: Path) -> None:
    rng = np.random.default_rng(17)
    db = KeyframeDatabase(RING)
    for i, d in enumerate(rng.random((700, 20, 60)).astype(np.float32)):
        db.add(d, i * S, 1000 + i, pose=yaw_pose(i, 2.0, 0.0, 0.1 * i) if i % 2 else None, key=d.mean(axis=1))
    path = tmp_path / "keyframes.npz"
    write_v1_file(path, db)
    v1_bytes = path.read_bytes()
    loaded = KeyframeDatabase.load(path, RING)
    assert len(loaded) == 700 and loaded.session == 1 and loaded.next_keyframe_id() == 1700
    np.testing.assert_array_equal(loaded.descriptors(range(700)), db.descriptors(range(700)))
    assert loaded.keyframe(3).pose is not None and loaded.keyframe(4).pose is None and loaded.cloud(3) is None
    for q in rng.random((10, 20)):
        assert loaded.query(q, 10) == db.query(q, 10)
    loaded.add(np.zeros((20, 60)), 701 * S, 1700, key=np.zeros(20), cloud=np.ones((5, 3)))
    loaded.save(path)
    assert path.is_dir() and (tmp_path / "keyframes.npz.v1-backup").read_bytes() == v1_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keyframes.npz", "keyframes.npz.v1-backup"]
    again = KeyframeDatabase.load(path, RING)
    assert len(again) == 701 and again.session == 2 and again.cloud(700).tolist() == [[1.0, 1.0, 1.0]] * 5
    np.testing.assert_array_equal(again.descriptors(range(700)), db.descriptors(range(700)))
    loaded.add(np.zeros((20, 60)), 702 * S, 1701, key=np.zeros(20))
    loaded.save(path)  # the converted store is appended to from then on
    assert [seg["count"] for seg in manifest(path)["segments"]] == [701, 1]


def test_a_conversion_killed_between_its_renames_is_finished_at_open(tmp_path: Path) -> None:
    path = tmp_path / "keyframes.npz"
    db = KeyframeDatabase(RING)
    for i in range(5):
        db.add(np.full((20, 60), i), i, i, key=np.full(20, i))
    write_v1_file(path, db)
    db = KeyframeDatabase.load(path, RING)
    db.add(np.zeros((20, 60)), 9, 9, key=np.zeros(20))
    db.save(tmp_path / ".keyframes.npz.0123abcd.tmp")  # the state of a kill after the backup rename: store built ...
    os.rename(path, tmp_path / "keyframes.npz.v1-backup")  # ... the v1 file moved aside, the store not yet renamed
    opened, message = open_database(path, RING)
    assert len(opened) == 6 and "finished converting" in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keyframes.npz", "keyframes.npz.v1-backup"] and path.is_dir()


def saved_file(tmp_path: Path) -> bytes:
    """A v1 file of 50 learned keyframes: the legacy format's damage is still caught."""
    rng = np.random.default_rng(5)
    db = KeyframeDatabase(LEARNED)
    for i, key in enumerate(rng.normal(size=(50, 256))):
        db.add(key, i, i)
    write_v1_file(tmp_path / "good.npz", db)
    return (tmp_path / "good.npz").read_bytes()
def test_truncated_file_is_a_database_error(tmp_path: Path) -> None:
    good = saved_file(tmp_path)
    for cut in (0, 3, 10, 200, len(good) // 3, len(good) // 2, len(good) - 30, len(good) - 1):
        path = tmp_path / f"cut{cut}.npz"
        path.write_bytes(good[:cut])
        with pytest.raises(CorruptDatabaseError, match=str(path)):
            KeyframeDatabase.load(path, LEARNED)


def test_damaged_or_foreign_files_are_database_errors(tmp_path: Path) -> None:
    good = saved_file(tmp_path)
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF  # a bit flip inside the keys/descriptors payload
    np.save(tmp_path / "plain.npy", np.zeros(3))
    np.savez(tmp_path / "other.npz", keys=np.zeros((2, 256), np.float32))
    cases = {
        "flipped.npz": bytes(flipped),
        "garbage.npz": np.random.default_rng(6).bytes(5000),
        "text.npz": b"keyframes: []\n",
        "plain.npy": (tmp_path / "plain.npy").read_bytes(),  # a numpy file, not a database
        "other.npz": (tmp_path / "other.npz").read_bytes(),  # a zip of arrays without our header
    }
    for name, data in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(CorruptDatabaseError, match=str(path)):
            KeyframeDatabase.load(path, LEARNED)


def test_checksum_catches_a_consistent_rewrite_of_the_arrays(tmp_path: Path) -> None:
    """Arrays changed inside a valid zip (CRCs recomputed) no longer match the header's sha256."""
    path = tmp_path / "db.npz"
    path.write_bytes(saved_file(tmp_path))
    with np.load(path) as z:
        arrays = {name: z[name] for name in z.files}
    arrays["stamps_ns"][3] += 1
    np.savez(path, **arrays)
    with zipfile.ZipFile(path) as z:
        assert z.testzip() is None  # every member's CRC is right: only the checksum can tell
    with pytest.raises(CorruptDatabaseError, match="checksum mismatch"):
        KeyframeDatabase.load(path, LEARNED)


def test_open_database_moves_corrupt_file_aside_and_keeps_its_bytes(tmp_path: Path) -> None:
    path = tmp_path / "db.npz"
    good = saved_file(tmp_path)
    asides = []
    for cut in (len(good) // 2, 100):  # twice, within the same second: the second must not replace the first
        path.write_bytes(good[:cut])
        db, message = open_database(path, LEARNED)
        assert len(db) == 0 and db.schema == LEARNED
        assert not path.exists()
        aside = aside_of(message)
        assert aside.parent == tmp_path and aside.name.startswith("db.npz.corrupt-") and aside.read_bytes() == good[:cut]
        assert "started an empty database" in message
        asides.append(aside)
    assert asides[0] != asides[1] and asides[0].read_bytes() == good[: len(good) // 2]
    db.add(np.zeros(256), 1, 0)
    db.save(path)
    assert len(open_database(path, LEARNED)[0]) == 1


def test_open_database_without_a_file_starts_empty(tmp_path: Path) -> None:
    db, message = open_database(tmp_path / "new" / "db.npz", RING)
    assert len(db) == 0 and message is None and db.session == 0
    db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20))
    db.save(tmp_path / "new" / "db.npz")  # the folder is created on save
    loaded, message = open_database(tmp_path / "new" / "db.npz", RING)
    assert len(loaded) == 1 and message is None


def test_open_database_refuses_a_directory_that_is_not_a_store(tmp_path: Path) -> None:
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "notes.txt").write_text("not a keyframe store")
    with pytest.raises(DatabaseError, match="is a directory but not a keyframe store"):
        open_database(tmp_path / "maps", RING)
    with pytest.raises(DatabaseError, match="is a directory but not a keyframe store"):
        KeyframeDatabase(RING).save(tmp_path / "maps")
    (tmp_path / "text.npz").write_text("a user's file")
    with pytest.raises(DatabaseError, match="exists and is not a keyframe database; not replacing it"):
        KeyframeDatabase(RING).save(tmp_path / "text.npz")
    assert (tmp_path / "maps" / "notes.txt").read_text() == "not a keyframe store"
    (tmp_path / "empty").mkdir()  # an empty directory is an empty database, and the first save fills it
    db, message = open_database(tmp_path / "empty", RING)
    assert len(db) == 0 and message is None
    db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20))
    db.save(tmp_path / "empty")
    assert len(KeyframeDatabase.load(tmp_path / "empty", RING)) == 1


def two_segment_store(path: Path) -> KeyframeDatabase:
    rng = np.random.default_rng(18)
    db = KeyframeDatabase(LEARNED, "scan")
    for n in (60, 30):
        for _ in range(n):
            db.add(rng.normal(size=256), len(db), len(db), cloud=cloud_of(len(db)))
        db.save(path)
    return db


def damage_store(path: Path, damage: str) -> Path:
    """Damage the store at `path` as `damage` says; the file its error must name."""
    seg = path / manifest(path)["segments"][1]["name"]
    if damage == "truncated segment file":
        data = (seg / "clouds.npy").read_bytes()
        (seg / "clouds.npy").write_bytes(data[: len(data) // 2])
        return seg / "clouds.npy"
    if damage == "flipped byte":
        data = bytearray((seg / "descriptors.npy").read_bytes())
        data[len(data) // 2] ^= 0x01
        (seg / "descriptors.npy").write_bytes(bytes(data))
        return seg / "descriptors.npy"
    if damage == "missing segment":
        shutil.rmtree(seg)
        return seg / "keys.npy"
    if damage == "foreign array, checksums rewritten":  # a consistent rewrite: only the array's shape can tell
        np.save(seg / "keys.npy", np.zeros((31, 256), np.float32))
        m = manifest(path)
        data = (seg / "keys.npy").read_bytes()
        m["segments"][1]["files"]["keys.npy"] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        (path / MANIFEST).write_text(json.dumps(m))
        return seg / "keys.npy"
    text = (path / MANIFEST).read_text()
    if damage == "truncated manifest":
        (path / MANIFEST).write_text(text[: len(text) // 2])
    elif damage == "manifest count wrong":
        (path / MANIFEST).write_text(json.dumps(json.loads(text) | {"count": 91}))
    elif damage == "segment name outside the store":
        m = json.loads(text)
        m["segments"][0]["name"] = "../../etc"
        (path / MANIFEST).write_text(json.dumps(m))
    return path / MANIFEST


STORE_DAMAGE = ["truncated segment file", "flipped byte", "missing segment", "foreign array, checksums rewritten",
                "truncated manifest", "manifest count wrong", "segment name outside the store"]


@pytest.mark.parametrize("damage", STORE_DAMAGE)
def test_a_damaged_store_is_refused_naming_the_file_and_moved_aside_whole(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "db.lprdb"
    two_segment_store(path)
    named = damage_store(path, damage)
    with pytest.raises(CorruptDatabaseError, match=re.escape(str(named))):
        KeyframeDatabase.load(path, LEARNED)
    before = tree(path)
    db, message = open_database(path, LEARNED)
    assert len(db) == 0 and not path.exists() and "started an empty database" in message
    aside = aside_of(message)
    assert aside.parent == tmp_path and aside.name.startswith("db.lprdb.corrupt-") and tree(aside) == before
    db.add(np.zeros(256), 1, 0)
    db.save(path)  # a new store where the damaged one was; the damaged one is kept as it was
    assert len(open_database(path, LEARNED)[0]) == 1 and tree(aside) == before


def test_leftovers_of_an_interrupted_save_are_ignored_by_load_and_removed_by_open(tmp_path: Path) -> None:
    path = tmp_path / "db.lprdb"
    two_segment_store(path)
    listed = [seg["name"] for seg in manifest(path)["segments"]]
    shutil.copytree(path / listed[1], path / "seg-000000090-000000120-0badc0de")  # renamed, manifest not yet replaced
    (path / ".seg-000000090-000000120-feedf00d.tmp").mkdir()  # a segment being written
    (path / ".seg-000000090-000000120-feedf00d.tmp" / "keys.npy").write_bytes(b"\x93NUMPY half")
    (path / ".manifest.json.5eed1234.tmp").write_text('{"format": "lpr_ros keyf')  # a manifest being written
    (tmp_path / ".db.lprdb.0123abcd.tmp").mkdir()  # a first save's store being built beside it
    (path / "README.txt").write_text("a user's note")  # not ours: kept
    (tmp_path / "other.txt").write_text("kept")
    with_leftovers = tree(tmp_path)
    assert len(KeyframeDatabase.load(path, LEARNED)) == 90 and tree(tmp_path) == with_leftovers  # load only reads
    db, message = open_database(path, LEARNED)
    assert len(db) == 90 and "removed what an interrupted save left" in message
    assert sorted(p.name for p in path.iterdir()) == sorted([*listed, MANIFEST, "README.txt"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.lprdb", "other.txt"]
    assert open_database(path, LEARNED)[1] is None  # nothing left to remove


@pytest.mark.slow
def test_kill_9_at_random_moments_during_saves_never_loses_a_completed_save(tmp_path: Path) -> None:
    """A real child process saving over and over (a segment of keyframes with clouds each time, merges now and then),
    SIGKILLed 20 times at random moments, most of them timed to fall inside a save whatever this machine's speed: the
    store loads every time with at least its last completed save."""
    runs = kill_during_saves(tmp_path / "soak.lprdb", runs=20, seed=3)
    assert all(r.loaded >= r.saved for r in runs), runs
    assert all(r.intact for r in runs), runs  # sampled keyframes and the newest are exactly what the child added
    assert sum(r.mid_save for r in runs) >= 10, runs  # most kills hit a save in progress ...
    assert sum(r.leftovers > 0 for r in runs) >= 5, runs  # ... and left a partial one that open_database removed
    assert runs[-1].loaded > runs[0].saved + 20 * 50  # and every restart went on saving


def test_bad_arguments_raise_clear_errors() -> None:
    db = KeyframeDatabase(RING)
    with pytest.raises(DatabaseError, match=r"descriptor has shape \(60, 20\); this database \(scan_context\) stores \(20, 60\)"):
        db.add(np.zeros((60, 20)), 0, 0, key=np.zeros(20))
    with pytest.raises(DatabaseError, match="key has 1200 values; this database"):
        db.add(np.zeros((20, 60)), 0, 0)  # Scan Context needs its ring key passed
    with pytest.raises(DatabaseError, match="descriptor contains NaN"):
        db.add(np.full((20, 60), np.nan), 0, 0, key=np.zeros(20))
    with pytest.raises(DatabaseError, match=r"stamp_ns must be an integer \(nanoseconds\), got float 1.5"):
        db.add(np.zeros((20, 60)), 1.5, 0, key=np.zeros(20))
    with pytest.raises(DatabaseError, match="pose must be a 4x4 matrix"):
        db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20), pose=np.eye(3))
    with pytest.raises(DatabaseError, match=r"cloud must be an N x 3 array of points in the sensor frame, got shape \(10, 4\)"):
        db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20), cloud=np.zeros((10, 4)))
    with pytest.raises(DatabaseError, match="cloud contains NaN"):
        db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20), cloud=np.full((10, 3), np.nan))
    with pytest.raises(DatabaseError, match=r"cloud has a coordinate of 70000 m; .* float16, which holds points within 65504 m"):
        db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20), cloud=np.array([[70000.0, 0, 0]]))
    assert len(db) == 0  # nothing half-added
    db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20))
    with pytest.raises(DatabaseError, match="key has 21 values"):
        db.query(np.zeros(21), 3)
    with pytest.raises(DatabaseError, match="k must be at least 1"):
        db.query(np.zeros(20), 0)
    with pytest.raises(DatabaseError, match="query_stamp_ns 5 is before before_stamp_ns 6"):
        db.query(np.zeros(20), 1, before_stamp_ns=6, query_stamp_ns=5)
    with pytest.raises(DatabaseError, match="keyframe index 1 out of range for a database of 1 keyframes"):
        db.descriptor(1)
    with pytest.raises(DatabaseError, match="positive sizes"):
        DatabaseSchema("scan_context", (20, 0), 20, "h")
    with pytest.raises(ConfigError, match="unknown database index 'faiss'; choose from kdtree, scan"):
        KeyframeDatabase(RING, index="faiss")
