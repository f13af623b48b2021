"""KeyframeDatabase: exact k-nearest search under the stamp exclusion, sessions, and files that fail safely."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from lpr_core.database import (
    CorruptDatabaseError,
    DatabaseSchema,
    KeyframeDatabase,
    SchemaMismatchError,
    open_database,
)
from lpr_core.errors import ConfigError, DatabaseError
from lpr_core.geometry import yaw_pose

REPO_ROOT = Path(__file__).resolve().parents[1]
RING = DatabaseSchema("scan_context", (20, 60), 20, "pre-h1")  # ring key indexed, 20 x 60 descriptor re-ranked
LEARNED = DatabaseSchema("fgf_net", (256,), 256, "pre-h2")  # the key is the descriptor
S = 1_000_000_000  # ns per second


class Recorder:
    """The test's own copy of what was added, for a brute-force answer independent of the database."""

    def __init__(self, db: KeyframeDatabase) -> None:
        self.db, self.keys, self.stamps, self.sessions = db, [], [], []

    def add(self, key: np.ndarray, stamp_ns: int, keyframe_id: int, pose: np.ndarray | None = None) -> None:
        key = key.astype(np.float32)
        ring = self.db.schema == RING  # Scan Context: ring key plus a 20 x 60 descriptor; learned: the key is the descriptor
        descriptor = np.repeat(key[:, None], 60, axis=1) if ring else key
        self.db.add(descriptor, stamp_ns, keyframe_id, pose=pose, key=key if ring else None)
        self.keys.append(key)
        self.stamps.append(stamp_ns)
        self.sessions.append(self.db.session)

    def brute_force(self, q: np.ndarray, k: int, before_stamp_ns: int | None) -> tuple[np.ndarray, np.ndarray]:
        keys, stamps, sessions = np.array(self.keys), np.array(self.stamps), np.array(self.sessions)
        eligible = (sessions < self.db.session) | (stamps < (np.inf if before_stamp_ns is None else before_stamp_ns))
        rows = np.flatnonzero(eligible)
        d = np.linalg.norm(keys[rows].astype(np.float64) - q.astype(np.float32).astype(np.float64), axis=1)
        order = np.lexsort((rows, d))[:k]
        return rows[order], d[order]

    def check(self, q: np.ndarray, k: int, before_stamp_ns: int | None) -> list:
        matches = self.db.query(q, k, before_stamp_ns)
        rows, d = self.brute_force(q, k, before_stamp_ns)
        assert [m.index for m in matches] == rows.tolist()
        np.testing.assert_allclose([m.key_distance for m in matches], d, rtol=1e-12)
        assert [m.stamp_ns for m in matches] == [self.stamps[i] for i in rows]
        return matches


def trajectory_keys(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """Keys drifting smoothly (a random walk, like a vehicle's descriptors), so the nearest keys are the recent ones."""
    return np.cumsum(rng.normal(scale=0.05, size=(n, dim)), axis=0) + rng.normal(scale=0.01, size=(n, dim))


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


SAVE_UNDER_FILE_SIZE_LIMIT = """
import resource, signal, sys
import numpy as np
from lpr_core.database import DatabaseSchema, KeyframeDatabase
from lpr_core.errors import ConfigError, DatabaseError

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG, as on a full quota
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
db = KeyframeDatabase(DatabaseSchema("scan_context", (20, 60), 20, "pre-h1"))
for i in range(300):
    db.add(np.full((20, 60), i, np.float32), i, i, key=np.full(20, i, np.float32))
try:
    db.save(sys.argv[1])
except DatabaseError as exc:
    print(exc)
    sys.exit(0)
sys.exit("save succeeded despite the file size limit")
"""


def test_failed_save_leaves_previous_file_intact(tmp_path: Path) -> None:
    path = tmp_path / "db.npz"
    old = KeyframeDatabase(RING)
    old.add(np.ones((20, 60)), 1, 7, key=np.ones(20))
    old.save(path)
    old_bytes = path.read_bytes()
    limit = len(old_bytes) * 4  # the new database (~1.5 MB) cannot be written in full
    proc = subprocess.run(
        [sys.executable, "-c", SAVE_UNDER_FILE_SIZE_LIMIT, str(path), str(limit)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"could not save keyframe database {path}" in proc.stdout and "File too large" in proc.stdout
    assert path.read_bytes() == old_bytes
    assert [p.name for p in tmp_path.iterdir()] == ["db.npz"]  # no temporary file left behind
    assert KeyframeDatabase.load(path, RING).keyframe(0).keyframe_id == 7


def test_database_of_another_model_or_preprocessing_is_refused_naming_both(tmp_path: Path) -> None:
    path = tmp_path / "db.npz"
    db = KeyframeDatabase(RING)
    db.add(np.ones((20, 60)), 1, 0, key=np.ones(20))
    db.save(path)
    before = path.read_bytes()
    with pytest.raises(SchemaMismatchError) as err:
        KeyframeDatabase.load(path, LEARNED)
    message = str(err.value)
    assert f"database {path} was built by model scan_context with preprocessing hash pre-h1" in message
    assert "this node runs model fgf_net with preprocessing hash pre-h2" in message
    with pytest.raises(SchemaMismatchError, match=r"pre-h1 .*; this node runs model scan_context with preprocessing hash h9"):
        open_database(path, DatabaseSchema("scan_context", (20, 60), 20, "h9"))
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["db.npz"]  # nothing moved or rewritten


def test_newer_format_version_is_refused_not_treated_as_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "db.npz"
    KeyframeDatabase(LEARNED).save(path)
    with np.load(path) as z:
        members = {name: z[name] for name in z.files}
    header = json.loads(members["header"].tobytes())
    header["format_version"] = 99
    members["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez(path, **members)
    with pytest.raises(SchemaMismatchError, match="format version 99; this build reads version 1"):
        open_database(path, LEARNED)
    assert path.exists()


def saved_file(tmp_path: Path) -> bytes:
    rng = np.random.default_rng(5)
    db = KeyframeDatabase(LEARNED)
    for i, key in enumerate(rng.normal(size=(50, 256))):
        db.add(key, i, i)
    db.save(tmp_path / "good.npz")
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
        aside = Path(message.split("moved it to ")[1].split(" and started")[0])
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


def test_open_database_refuses_a_directory(tmp_path: Path) -> None:
    with pytest.raises(DatabaseError, match="is not a file"):
        open_database(tmp_path, RING)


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
    assert len(db) == 0  # nothing half-added
    db.add(np.zeros((20, 60)), 0, 0, key=np.zeros(20))
    with pytest.raises(DatabaseError, match="key has 21 values"):
        db.query(np.zeros(21), 3)
    with pytest.raises(DatabaseError, match="k must be at least 1"):
        db.query(np.zeros(20), 0)
    with pytest.raises(DatabaseError, match="keyframe index 1 out of range for a database of 1 keyframes"):
        db.descriptor(1)
    with pytest.raises(DatabaseError, match="positive sizes"):
        DatabaseSchema("scan_context", (20, 0), 20, "h")
    with pytest.raises(ConfigError, match="unknown database index 'faiss'; choose from kdtree, scan"):
        KeyframeDatabase(RING, index="faiss")
