"""Keyframe database: exact k-nearest search over keys, full descriptors for re-ranking, keyframe clouds, sessions,
and a directory store whose saves write only what was added, run beside detection and survive kill -9.

Keyframes. Each stores a search key (the float32 vector searched: Scan Context's ring key, or a learned model's
whole descriptor), the full descriptor (float32, the schema's fixed shape), its keyframe id, its stamp in integer
nanoseconds (as `Scan.stamp_ns`), its pose (4x4, NaN when unknown), the session it was added in and, optionally, its
downsampled cloud (N x 3, in the sensor frame). Clouds are kept as float16: rounding moves a coordinate by at most
|x| * 2^-11 (0.05 %), so by at most 1.6 cm within 64 m of the sensor and 3.1 cm within 128 m (float16's grid is
3.1 cm wide at 50 m); `cloud(i)` returns them as float32.

Sessions and the exclusion window. Keyframes loaded from a store, and those added before `start_new_session()`,
belong to earlier sessions. `query(key, k, before_stamp_ns, query_stamp_ns)` excludes current-session keyframes
stamped at or after `before_stamp_ns`, and keyframes of earlier sessions stamped within [before_stamp_ns,
query_stamp_ns] (a node restarted a second after saving must not match its own last keyframes); an earlier
session's keyframe stamped after the query stays eligible (a recording replayed, another clock). Without
`query_stamp_ns`, earlier sessions are always eligible.

Store (format version 2): `path` names a directory (e.g. `map.lprdb`) holding
  manifest.json  {"format", "format_version": 2, "revision", "saved_utc", "schema", "count", "points", "segments"};
                 each segment {"name", "first", "count", "points", "files": {file: {"bytes", "sha256"}}}. It is
                 replaced atomically and is the commit point of every save.
  seg-<first>-<end>-<token>/  keyframes [first, end), never modified once written: keys, descriptors, keyframe_ids,
                 stamps_ns, poses, sessions, cloud_sizes (points per keyframe, -1 for none) and clouds (the chunk's
                 clouds concatenated, float16), each a plain .npy file.
A save writes the keyframes added since this database's last save to that store as one new segment (under a
temporary name, fsync, rename), then replaces the manifest: its cost grows with the new keyframes, not with the
database. When the newest COMPACT_FANOUT segments are all of one size tier (1-7, 8-63, 64-511, ... keyframes) and
hold at most SEGMENT_MAX_ROWS together, the save also merges them into one, so a store keeps O(log n) small segments
plus one per SEGMENT_MAX_ROWS keyframes. Killed at any moment, a save leaves the previous manifest and every segment
it lists; an unlisted segment or a `.*.tmp` entry is what an interrupted save left: `load` ignores it, `open_database`
removes it. Loading checks every file's size and sha256 (files in parallel threads; CorruptDatabaseError naming the
file); keys and metadata are read into memory, descriptors and clouds are memory-mapped.

Legacy (format version 1): a single uncompressed .npz file (the arrays above but clouds, and a JSON header with
schema, format version, count and sha256) still loads, into memory. Saving to the path of a v1 file converts it: the
store is built beside it, the file is moved to `<path>.v1-backup` (`-1`, `-2`, ... when taken), the store takes its
name. A kill between those two renames is rolled forward by the next `open_database`.

Threads. One thread (the owner) calls add, query, the readers, start_new_session, snapshot and save. `snapshot()`
is cheap (the count and references to what was added, which later adds never change) and `write_snapshot` may run
on another thread while the owner goes on adding and querying; writes are serialized by a lock. The owner adopts a
finished write at its next add or snapshot: the saved keyframes' descriptors and clouds are then read from the
written segments and their memory is freed. One process writes a store at a time.
"""

from __future__ import annotations

import bisect
import contextlib
import glob
import hashlib
import io
import json
import os
import re
import secrets
import shutil
import threading
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.errors import ConfigError, DatabaseError
from lpr_core.files import atomic_write

FORMAT_NAME = "lpr_ros keyframe database"
FORMAT_VERSION = 2  # the directory store
LEGACY_FORMAT_VERSION = 1  # the single .npz file, still read
INDEXES = ("kdtree", "scan")  # the search index; both give exact answers (see KeyframeDatabase)
MIN_TAIL = 256  # keyframes scanned exactly before the first KD-tree is built
TAIL_FRACTION = 0.1  # rebuild once the unindexed tail exceeds this fraction of the indexed keyframes
DESCRIPTOR_BLOCK = 1024  # descriptors live in blocks of this many rows, so growing never copies them
CLOUD_CHUNK_POINTS = 1 << 18  # unsaved clouds share float16 chunks of this many points (1.5 MB, freed once saved)
COMPACT_FANOUT = 8  # merge the newest segments when this many are of one size tier
SEGMENT_MAX_ROWS = 8192  # no merge makes a segment larger; a whole-database write splits into segments of this size
MANIFEST = "manifest.json"
V1_BACKUP = ".v1-backup"
ZIP_MAGIC = b"PK\x03\x04"
CLOUD_DTYPE = np.float16
_SEGMENT_NAME = re.compile(r"seg-\d{9}-\d{9}-[0-9a-f]{8}")
_READ_CHUNK = 1 << 24  # bytes written at a time
_HASH_CHUNK = 1 << 20  # bytes read and hashed at a time
VERIFY_THREADS = min(8, os.cpu_count() or 1)  # files checksummed in parallel at load


class CorruptDatabaseError(DatabaseError):
    """The file is not a readable keyframe database: truncated, damaged, or not one at all."""


class SchemaMismatchError(DatabaseError):
    """The file is a valid database of another model, preprocessing, descriptor layout or format version."""


@dataclass(frozen=True)
class DatabaseSchema:
    """What the descriptors in a database mean; a file is only usable by a node with an equal schema."""

    model: str
    descriptor_shape: tuple[int, ...]
    key_dim: int
    preprocessing_hash: str

    def __post_init__(self) -> None:
        shape = tuple(int(s) for s in np.atleast_1d(self.descriptor_shape))
        object.__setattr__(self, "descriptor_shape", shape)
        object.__setattr__(self, "key_dim", int(self.key_dim))
        if not isinstance(self.model, str) or not self.model or not isinstance(self.preprocessing_hash, str):
            got = f"{self.model!r}, {self.preprocessing_hash!r}"
            raise DatabaseError(f"database schema needs a model name and a preprocessing hash string, got {got}")
        if not all(s > 0 for s in shape) or self.key_dim <= 0:
            raise DatabaseError(f"database schema needs positive sizes, got descriptor shape {shape}, key dim {self.key_dim}")

    def describe(self) -> str:
        shape = "x".join(map(str, self.descriptor_shape))
        return f"model {self.model} with preprocessing hash {self.preprocessing_hash} (descriptor {shape}, key {self.key_dim})"


@dataclass(frozen=True)
class Match:
    """One query result: the keyframe at `index` in the database, `key_distance` (Euclidean) from the query key."""

    index: int
    keyframe_id: int
    stamp_ns: int
    key_distance: float


@dataclass(frozen=True)
class Keyframe:
    """A stored keyframe's metadata; pose is None when it was not known."""

    index: int
    keyframe_id: int
    stamp_ns: int
    pose: np.ndarray | None
    session: int


def _layout(schema: DatabaseSchema) -> dict[str, tuple[tuple[int, ...], type]]:
    """The per-keyframe arrays (those of a v1 file): name -> (row shape, dtype)."""
    return {
        "keys": ((schema.key_dim,), np.float32),
        "descriptors": (schema.descriptor_shape, np.float32),
        "keyframe_ids": ((), np.int64),
        "stamps_ns": ((), np.int64),
        "poses": ((4, 4), np.float64),  # NaN when unknown
        "sessions": ((), np.int64),
    }


def _segment_layout(schema: DatabaseSchema) -> dict[str, tuple[tuple[int, ...], type]]:
    """The per-keyframe arrays of a segment: those of a v1 file plus cloud_sizes (points per cloud, -1 for none)."""
    return {**_layout(schema), "cloud_sizes": ((), np.int64)}


def _memory_layout(schema: DatabaseSchema) -> dict[str, tuple[tuple[int, ...], type]]:
    """The per-keyframe arrays always held in memory (descriptors and clouds may be memory-mapped instead)."""
    return {name: spec for name, spec in _segment_layout(schema).items() if name != "descriptors"}


class _GrowingArray:
    """Rows appended in amortised O(1) by doubling one contiguous buffer; `view()` is the filled part.

    Rows below the count are never written again, so a view taken earlier keeps its contents while rows are added.
    """

    def __init__(self, row_shape: tuple[int, ...], dtype: type) -> None:
        self._n = 0
        self._buf = np.empty((64, *row_shape), dtype=dtype)

    def extend(self, rows: np.ndarray) -> None:
        m = len(rows)
        if self._n + m > len(self._buf):
            grown = np.empty((max(2 * len(self._buf), self._n + m), *self._buf.shape[1:]), dtype=self._buf.dtype)
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        self._buf[self._n : self._n + m] = rows
        self._n += m

    def append(self, row: np.ndarray | int) -> None:
        if self._n == len(self._buf):
            self.extend(np.asarray(row, dtype=self._buf.dtype)[None])
            return
        self._buf[self._n] = row
        self._n += 1

    def view(self) -> np.ndarray:
        return self._buf[: self._n]


class _BlockArray:
    """Rows kept in fixed-size blocks, so appending never copies what is stored (100k Scan Contexts are ~0.5 GB).
    Rows are numbered from 0; blocks whose rows are all read from a store instead are dropped (None)."""

    def __init__(self, row_shape: tuple[int, ...], dtype: type, start: int = 0) -> None:
        self._row_shape, self._dtype = row_shape, dtype
        self._blocks: list[np.ndarray | None] = [None] * (start // DESCRIPTOR_BLOCK)
        self._n = start

    def extend(self, rows: np.ndarray) -> None:
        done = 0
        while done < len(rows):
            if self._n // DESCRIPTOR_BLOCK == len(self._blocks):
                self._blocks.append(np.empty((DESCRIPTOR_BLOCK, *self._row_shape), dtype=self._dtype))
            offset = self._n % DESCRIPTOR_BLOCK
            m = min(DESCRIPTOR_BLOCK - offset, len(rows) - done)
            self._blocks[-1][offset : offset + m] = rows[done : done + m]
            done += m
            self._n += m

    def row(self, i: int) -> np.ndarray:
        return self._blocks[i // DESCRIPTOR_BLOCK][i % DESCRIPTOR_BLOCK]

    def blocks(self) -> list[np.ndarray | None]:
        return list(self._blocks)

    def drop_below(self, n: int) -> None:
        for j in range(min(n // DESCRIPTOR_BLOCK, len(self._blocks))):
            self._blocks[j] = None


class _CloudArena:
    """Clouds of keyframes not (yet) read from a store: read-only float16 views into shared chunks of
    CLOUD_CHUNK_POINTS points, large allocations that go back to the OS once no kept row uses them."""

    def __init__(self, n: int = 0) -> None:
        self._rows: list[np.ndarray | None] = [None] * n
        self._chunk = np.empty((0, 3), CLOUD_DTYPE)
        self._used = 0
        self._dropped = 0

    def append(self, cloud: np.ndarray | None) -> None:
        if cloud is not None and len(cloud) <= CLOUD_CHUNK_POINTS:
            if self._used + len(cloud) > len(self._chunk):
                self._chunk, self._used = np.empty((CLOUD_CHUNK_POINTS, 3), CLOUD_DTYPE), 0
            view = self._chunk[self._used : self._used + len(cloud)]
            view[:] = cloud
            self._used += len(cloud)
            cloud = view
        if cloud is not None:
            cloud.flags.writeable = False
        self._rows.append(cloud)

    def extend_empty(self, m: int) -> None:
        self._rows.extend([None] * m)

    def row(self, i: int) -> np.ndarray | None:
        return self._rows[i]

    def rows(self, start: int, end: int) -> list[np.ndarray | None]:
        return self._rows[start:end]

    def drop_below(self, n: int) -> None:
        for i in range(self._dropped, min(n, len(self._rows))):
            self._rows[i] = None
        self._dropped = max(self._dropped, n)


@dataclass(frozen=True, eq=False)
class _Segment:
    """A written segment: its manifest entry, its memory-mapped descriptors and clouds, and where each cloud starts."""

    entry: dict
    descriptors: np.ndarray
    clouds: np.ndarray
    offsets: np.ndarray  # (count + 1,): keyframe first + j's cloud is clouds[offsets[j]:offsets[j + 1]]

    @property
    def first(self) -> int:
        return self.entry["first"]

    @property
    def end(self) -> int:
        return self.entry["first"] + self.entry["count"]


class _Stored:
    """Rows [0, mapped) read from written segments, contiguous and in order."""

    def __init__(self, segments: Sequence[_Segment] = ()) -> None:
        self.segments = tuple(segments)
        self.starts = [s.first for s in self.segments]
        self.mapped = self.segments[-1].end if self.segments else 0

    def locate(self, i: int) -> tuple[_Segment, int]:
        segment = self.segments[bisect.bisect_right(self.starts, i) - 1]
        return segment, i - segment.first


@dataclass(frozen=True)
class _Committed:
    """What this database last wrote to (or loaded from) a store: the manifest revision, its count and segments."""

    revision: str
    count: int
    segments: tuple[_Segment, ...]


@dataclass(frozen=True, eq=False)
class DatabaseSnapshot:
    """The keyframes a database held when `snapshot()` was taken, for `write_snapshot` (on any thread).

    Holds references only: rows below `count` are never modified, so adds after the snapshot do not change it.
    """

    owner: KeyframeDatabase
    count: int
    rows: dict[str, np.ndarray] = field(repr=False)  # the in-memory per-keyframe arrays, rows [0, count)
    stored: _Stored = field(repr=False)  # rows [0, stored.mapped) have descriptors and clouds in segments
    descriptor_blocks: list[np.ndarray | None] = field(repr=False)  # the rest: in these blocks
    clouds: list[np.ndarray | None] = field(repr=False)  # and these clouds, rows [stored.mapped, count)

    def __len__(self) -> int:
        return self.count

    def descriptor_chunks(self, start: int, end: int) -> Iterator[np.ndarray]:
        """The descriptors of rows [start, end), in order, as a few contiguous chunks."""
        i = start
        while i < end:
            if i < self.stored.mapped:
                segment, j = self.stored.locate(i)
                stop = min(end, segment.end) - segment.first
                yield segment.descriptors[j:stop]
            else:
                j = i % DESCRIPTOR_BLOCK
                stop = min(end - i + j, DESCRIPTOR_BLOCK)
                yield self.descriptor_blocks[i // DESCRIPTOR_BLOCK][j:stop]
            i += stop - j

    def cloud_chunks(self, start: int, end: int) -> Iterator[np.ndarray]:
        """The clouds of rows [start, end) (those that have one), in order, as float16 chunks."""
        i = start
        while i < end:
            if i < self.stored.mapped:
                segment, j = self.stored.locate(i)
                stop = min(end, segment.end) - segment.first
                yield segment.clouds[segment.offsets[j] : segment.offsets[stop]]
                i += stop - j
            else:
                cloud = self.clouds[i - self.stored.mapped]
                if cloud is not None:
                    yield cloud
                i += 1


class KeyframeDatabase:
    """Keyframes of one model, searchable by key with exact k-nearest results under a stamp exclusion.

    Two search indexes give the same exact answers (`index`, the `database_index` parameter):
    - "scan": one float32 matrix-vector product over the eligible keys, then an exact float64 re-rank.
      Its cost does not depend on how the keys are distributed, and `lpr bench database` measures it faster than
      the tree at every size up to 100k keyframes on trajectory-like keys: ~3x at 100k ring keys, ~30x in 256-d,
      where a KD-tree visits nearly every leaf. The learned models' 256-d descriptors should use it.
    - "kdtree" (default, Scan Context's ring keys): a scipy cKDTree over the first `indexed` keys plus an exact
      scan of the tail added since. It is
      rebuilt when the tail exceeds max(MIN_TAIL, TAIL_FRACTION * indexed): a query then scans at most ~10% of
      the keys, and rebuild sizes grow geometrically (x1.1), so the total rebuild work is about 11 final-size
      builds (each add pays ~11 tree insertions amortised) and the worst add is one rebuild. A fixed M would make
      either the scan or the rebuild work grow with n. It pays off only for keys whose neighbourhoods are tight
      relative to their spread, or far beyond 100k keyframes.
    """

    def __init__(self, schema: DatabaseSchema, index: str = "kdtree", arrays: dict[str, np.ndarray] | None = None) -> None:
        """An empty database, or (from a v1 file) one holding `arrays` in memory as keyframes of earlier sessions."""
        if index not in INDEXES:
            raise ConfigError(f"unknown database index {index!r}; choose from {', '.join(INDEXES)}")
        self.schema = schema
        self.index = index
        self._rows = {name: _GrowingArray(shape, dtype) for name, (shape, dtype) in _memory_layout(schema).items()}
        self._sq_norms = _GrowingArray((), np.float32)  # for the scan
        self._max_sq_norm = 0.0
        self._n = 0
        self._stored = _Stored()  # rows whose descriptors and clouds are read from segments
        self._descriptors = _BlockArray(schema.descriptor_shape, np.float32)  # the other rows' descriptors
        self._clouds = _CloudArena()  # and clouds
        self._session = self._session_start = 0  # rows [0, _session_start): earlier sessions
        self._stamps_sorted = True  # current-session stamps non-decreasing: the eligible rows are a prefix
        self._earlier_by_stamp: tuple[int, np.ndarray, np.ndarray] | None = None  # (session start, order, sorted stamps)
        self._tree: cKDTree | None = None
        self._n_indexed = 0
        self._write_lock = threading.Lock()  # one write_snapshot at a time
        self._adopt_lock = threading.Lock()
        self._adoptable: _Stored | None = None  # segments a finished write left for the owner to read from
        self._committed: dict[str, _Committed] = {}  # by real path of the store
        if arrays is not None:
            n = len(arrays["keys"])
            self._append_rows({**arrays, "cloud_sizes": np.full(n, -1, np.int64)})
            self._descriptors.extend(arrays["descriptors"])
            self._clouds.extend_empty(n)
            self._loaded()

    def _append_rows(self, rows: dict[str, np.ndarray]) -> None:
        """Append loaded rows to the in-memory arrays (descriptors and clouds are the caller's)."""
        for name, grown in self._rows.items():
            grown.extend(rows[name])
        keys = rows["keys"]
        sq_norms = np.einsum("ij,ij->i", keys, keys)
        self._sq_norms.extend(sq_norms)
        self._max_sq_norm = max(self._max_sq_norm, float(sq_norms.max(initial=0.0)))
        self._n += len(keys)

    def _loaded(self) -> None:
        """Every row so far is of an earlier session; build the index."""
        self._session = int(self._rows["sessions"].view().max()) + 1 if self._n else 0
        self._session_start = self._n
        if self._n and self.index == "kdtree":
            self._rebuild_index()

    def __len__(self) -> int:
        return self._n

    @property
    def session(self) -> int:
        """The current session number (0 for a new database; one more than the newest session in a loaded file)."""
        return self._session

    def start_new_session(self) -> int:
        """Make every keyframe so far an earlier session's (e.g. when the clock jumps back); the new session number."""
        self._adopt()
        self._session += 1
        self._session_start = self._n
        self._stamps_sorted = True
        return self._session

    def next_keyframe_id(self) -> int:
        """One more than the largest stored keyframe id (0 when empty), so ids stay unique across sessions."""
        ids = self._rows["keyframe_ids"].view()
        return int(ids.max()) + 1 if len(ids) else 0

    @property
    def indexed(self) -> int:
        """How many keyframes the KD-tree holds (0 with the scan index); the rest (the tail) are scanned exactly."""
        return self._n_indexed

    # ---- adding ----------------------------------------------------------------------------------------------

    def add(
        self,
        descriptor: np.ndarray,
        stamp_ns: int,
        keyframe_id: int,
        pose: np.ndarray | None = None,
        key: np.ndarray | None = None,
        cloud: np.ndarray | None = None,
    ) -> int:
        """Store a keyframe of the current session; key defaults to descriptor.ravel(); cloud (N x 3, sensor frame)
        is kept as float16. Returns its index."""
        descriptor = _finite_array(descriptor, "descriptor")
        if descriptor.shape != self.schema.descriptor_shape:
            expected = self.schema.descriptor_shape
            raise DatabaseError(f"descriptor has shape {descriptor.shape}; this database ({self.schema.model}) stores {expected}")
        points = None if cloud is None else _cloud_array(cloud)
        row = {
            "keys": self._check_key(descriptor.ravel() if key is None else key),
            "keyframe_ids": _integer(keyframe_id, "keyframe_id"),
            "stamps_ns": _integer(stamp_ns, "stamp_ns"),
            "poses": np.full((4, 4), np.nan) if pose is None else _pose_matrix(pose),
            "sessions": self._session,
            "cloud_sizes": -1 if points is None else len(points),
        }
        self._adopt()
        if self._n > self._session_start and row["stamps_ns"] < self._rows["stamps_ns"].view()[-1]:
            self._stamps_sorted = False
        for name, value in row.items():
            self._rows[name].append(value)
        self._descriptors.extend(descriptor[None])
        self._clouds.append(points)
        sq_norm = float(row["keys"] @ row["keys"])
        self._sq_norms.append(sq_norm)
        self._max_sq_norm = max(self._max_sq_norm, sq_norm)
        self._n += 1
        if self.index == "kdtree" and self._n - self._n_indexed > max(MIN_TAIL, TAIL_FRACTION * self._n_indexed):
            self._rebuild_index()
        return self._n - 1

    def _rebuild_index(self) -> None:
        # Unbalanced, non-compact nodes build faster and query as fast on trajectory-like keys.
        self._tree = cKDTree(self._rows["keys"].view(), balanced_tree=False, compact_nodes=False)
        self._n_indexed = self._n

    # ---- querying --------------------------------------------------------------------------------------------

    def query(
        self, key: np.ndarray, k: int, before_stamp_ns: int | None = None, query_stamp_ns: int | None = None
    ) -> list[Match]:
        """The k nearest eligible keyframes by key, nearest first (ties by index); fewer only when fewer are eligible.

        Eligible (all when before_stamp_ns is None): current-session keyframes stamped strictly before
        `before_stamp_ns`; earlier sessions' keyframes unless stamped within [before_stamp_ns, query_stamp_ns]
        (all of them when query_stamp_ns is None). Distances are Euclidean, computed in float64.
        """
        q = self._check_key(key)
        k = _integer(k, "k")
        if k < 1:
            raise DatabaseError(f"k must be at least 1, got {k}")
        end, mask = self._eligible(before_stamp_ns, query_stamp_ns)
        candidates = np.concatenate([self._search_tree(q, k, end, mask), self._scan(q, k, self._n_indexed, end, mask)])
        distances = np.linalg.norm(self._rows["keys"].view()[candidates].astype(np.float64) - q.astype(np.float64), axis=1)
        order = np.lexsort((candidates, distances))[:k]
        ids, stamps = self._rows["keyframe_ids"].view(), self._rows["stamps_ns"].view()
        nearest = zip(candidates[order], distances[order], strict=True)
        return [Match(int(i), int(ids[i]), int(stamps[i]), float(d)) for i, d in nearest]

    def _eligible(self, before_stamp_ns: int | None, query_stamp_ns: int | None) -> tuple[int, np.ndarray | None]:
        """(end, mask): rows from `end` on are ineligible; below it, those where mask is True (all when mask is None)."""
        if before_stamp_ns is None:
            return self._n, None
        before = _integer(before_stamp_ns, "before_stamp_ns")
        start, stamps = self._session_start, self._rows["stamps_ns"].view()
        end = start + int(np.searchsorted(stamps[start:], before, side="left")) if self._stamps_sorted else self._n
        in_window = np.empty(0, dtype=np.intp)
        if query_stamp_ns is not None:
            query = _integer(query_stamp_ns, "query_stamp_ns")
            if query < before:
                raise DatabaseError(f"query_stamp_ns {query} is before before_stamp_ns {before}: the window would be negative")
            in_window = self._earlier_stamped_within(before, query)
        if self._stamps_sorted and not len(in_window):
            return end, None
        mask = np.ones(end, dtype=bool)
        if not self._stamps_sorted:
            mask[start:] = stamps[start:] < before
        mask[in_window] = False
        return end, mask

    def _earlier_stamped_within(self, low: int, high: int) -> np.ndarray:
        """Rows of earlier sessions stamped within [low, high], found in their stamp order (cached per session)."""
        start = self._session_start
        if self._earlier_by_stamp is None or self._earlier_by_stamp[0] != start:
            order = np.argsort(self._rows["stamps_ns"].view()[:start], kind="stable")
            self._earlier_by_stamp = (start, order, self._rows["stamps_ns"].view()[order])
        _, order, sorted_stamps = self._earlier_by_stamp
        return order[np.searchsorted(sorted_stamps, low, side="left") : np.searchsorted(sorted_stamps, high, side="right")]

    def _search_tree(self, q: np.ndarray, k: int, end: int, mask: np.ndarray | None) -> np.ndarray:
        """Tree rows that include the k nearest eligible ones (more may be returned, never fewer)."""
        m = min(self._n_indexed, end)
        if m == 0:
            return np.empty(0, dtype=np.intp)
        excluded = self._n_indexed - (m if mask is None else int(np.count_nonzero(mask[:m])))
        if excluded > k:  # the tree would have to walk past many excluded neighbours: a scan is cheaper
            return self._scan(q, k, 0, m, mask)
        # Among the k + excluded nearest tree rows at least k are eligible, so the k nearest eligible rows are among them.
        _, idx = self._tree.query(q, k=k + excluded)
        idx = np.atleast_1d(idx)
        idx = idx[idx < m]
        return idx if mask is None else idx[mask[idx]]

    def _scan(self, q: np.ndarray, k: int, start: int, end: int, mask: np.ndarray | None) -> np.ndarray:
        """Rows in [start, end) that include the k nearest eligible ones: a float32 matrix-vector scan.

        Squared distances less |q|^2 come from |x|^2 - 2 x.q; every row within twice that sum's float32 rounding
        bound of the k-th smallest is kept, so the float64 re-ranking in `query` sees the true k nearest.
        """
        if end <= start:
            return np.empty(0, dtype=np.intp)
        d2 = self._sq_norms.view()[start:end] - 2 * (self._rows["keys"].view()[start:end] @ q)
        if mask is not None:
            d2[~mask[start:end]] = np.inf
        if (end - start if mask is None else np.count_nonzero(mask[start:end])) <= k:
            return start + np.flatnonzero(np.isfinite(d2))
        kth = np.partition(d2, k - 1)[k - 1]
        x = np.sqrt(self._max_sq_norm)
        rounding = (self.schema.key_dim + 2) * float(np.finfo(np.float32).eps) * (x * x + 2 * x * float(np.linalg.norm(q)))
        return start + np.flatnonzero(d2 <= kth + 2 * rounding)

    # ---- reading stored keyframes ------------------------------------------------------------------------------

    def descriptor(self, index: int) -> np.ndarray:
        """A copy of the full descriptor stored at `index` (for the model's own re-ranking distance)."""
        return np.array(self._descriptor_row(self._check_index(index)))

    def descriptors(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """The full descriptors at `indices`, stacked: (len(indices), *descriptor_shape)."""
        out = np.empty((len(indices), *self.schema.descriptor_shape), dtype=np.float32)
        for j, index in enumerate(indices):
            out[j] = self._descriptor_row(self._check_index(index))
        return out

    def _descriptor_row(self, index: int) -> np.ndarray:
        if index < self._stored.mapped:
            segment, j = self._stored.locate(index)
            return segment.descriptors[j]
        return self._descriptors.row(index)

    def cloud(self, index: int) -> np.ndarray | None:
        """The keyframe cloud stored at `index` as a new float32 N x 3 array (float16 precision), None if it had none."""
        index = self._check_index(index)
        if self._rows["cloud_sizes"].view()[index] < 0:
            return None
        if index < self._stored.mapped:
            segment, j = self._stored.locate(index)
            return segment.clouds[segment.offsets[j] : segment.offsets[j + 1]].astype(np.float32)
        return self._clouds.row(index).astype(np.float32)

    def key(self, index: int) -> np.ndarray:
        """A copy of the search key stored at `index`."""
        return self._rows["keys"].view()[self._check_index(index)].copy()

    def keyframe_ids(self) -> np.ndarray:
        """Every stored keyframe id, by index (a copy): a restart maps 100k ids without 100k `keyframe` calls."""
        return self._rows["keyframe_ids"].view().copy()

    def keyframe(self, index: int) -> Keyframe:
        """Metadata of the keyframe at `index`."""
        index = self._check_index(index)
        pose = self._rows["poses"].view()[index]
        return Keyframe(
            index,
            int(self._rows["keyframe_ids"].view()[index]),
            int(self._rows["stamps_ns"].view()[index]),
            None if np.isnan(pose).any() else pose.copy(),
            int(self._rows["sessions"].view()[index]),
        )

    def _check_index(self, index: int) -> int:
        index = _integer(index, "index")
        if not 0 <= index < self._n:
            raise DatabaseError(f"keyframe index {index} out of range for a database of {self._n} keyframes")
        return index

    def _check_key(self, key: np.ndarray) -> np.ndarray:
        key = _finite_array(key, "key").ravel()
        if key.size != self.schema.key_dim:
            raise DatabaseError(f"key has {key.size} values; this database ({self.schema.model}) indexes {self.schema.key_dim}")
        return key

    # ---- files -------------------------------------------------------------------------------------------------

    def snapshot(self) -> DatabaseSnapshot:
        """What the database holds now, for `write_snapshot` on another thread (owner thread; O(unsaved keyframes))."""
        self._adopt()
        return DatabaseSnapshot(
            self,
            self._n,
            {name: grown.view() for name, grown in self._rows.items()},
            self._stored,
            self._descriptors.blocks(),
            self._clouds.rows(self._stored.mapped, self._n),
        )

    def write_snapshot(self, snapshot: DatabaseSnapshot, path: str | Path) -> None:
        """Write `snapshot` to the store at `path`, atomically: only the keyframes it lacks when the store is as this
        database last wrote or loaded it (nothing when it holds them all), every keyframe otherwise. May run on
        another thread than the owner's."""
        if snapshot.owner is not self:
            raise DatabaseError("a snapshot can only be written by the database it was taken of")
        path = Path(path)
        with self._write_lock:
            try:
                committed = self._write(snapshot, path)
            except OSError as exc:
                raise DatabaseError(f"could not save keyframe database {path}: {exc}; the database there is unchanged") from exc
            self._committed[os.path.realpath(path)] = committed
            with self._adopt_lock:
                if committed.count > (self._adoptable.mapped if self._adoptable else 0):
                    self._adoptable = _Stored(committed.segments)

    def save(self, path: str | Path) -> None:
        """Write the database to the store at `path` (snapshot, then write_snapshot): on any failure the store
        (or v1 file) there is left as it was."""
        self.write_snapshot(self.snapshot(), path)

    def _adopt(self) -> None:
        """Read the keyframes a finished write saved from its segments and free their memory (owner thread)."""
        if self._adoptable is None:
            return
        with self._adopt_lock:
            stored, self._adoptable = self._adoptable, None
        if stored is not None and stored.mapped > self._stored.mapped:
            self._stored = stored
            self._descriptors.drop_below(stored.mapped)
            self._clouds.drop_below(stored.mapped)

    def _write(self, snapshot: DatabaseSnapshot, path: Path) -> _Committed:
        """Commit `snapshot` to the store at `path`: appended to it, rewritten into it, or created (a v1 file converted)."""
        if (path / MANIFEST).is_file():
            try:
                manifest = _read_manifest(path)
            except CorruptDatabaseError:  # a damaged store is replaced, as a damaged file would be
                return self._rewrite_store(snapshot, path)
            prior = self._committed.get(os.path.realpath(path))
            if prior is None or manifest["revision"] != prior.revision:
                return self._rewrite_store(snapshot, path)
            if prior.count >= snapshot.count:  # the store already holds these keyframes (and maybe more)
                return prior
            return self._append_to_store(snapshot, path, manifest, prior)
        if path.is_dir() and any(path.iterdir()):
            raise DatabaseError(f"{path} is a directory but not a keyframe store (no {MANIFEST}); not writing into it")
        if path.is_file() and not _looks_like_v1(path):
            raise DatabaseError(f"{path} exists and is not a keyframe database; not replacing it")
        return self._create_store(snapshot, path)

    def _append_to_store(self, snapshot: DatabaseSnapshot, store: Path, manifest: dict, prior: _Committed) -> _Committed:
        """Write the keyframes after `prior.count` as a new segment, merge the newest ones when due, commit the manifest."""
        entries, written = list(manifest["segments"]), []
        try:
            written.append(_write_segment(store, snapshot, prior.count, snapshot.count))
            entries.append(written[-1])
            while tail := _segments_to_merge(entries):
                written.append(_write_segment(store, snapshot, tail[0]["first"], tail[-1]["first"] + tail[-1]["count"]))
                entries[-len(tail) :] = [written[-1]]
            revision = _write_manifest(store, self.schema, entries)
        except BaseException:
            for entry in written:
                shutil.rmtree(store / entry["name"], ignore_errors=True)
            raise
        kept = {e["name"] for e in entries}
        for entry in [*manifest["segments"], *written]:
            if entry["name"] not in kept:
                shutil.rmtree(store / entry["name"], ignore_errors=True)  # merged: an orphan open_database removes if left
        mapped = {s.entry["name"]: s for s in prior.segments}
        segments = tuple(mapped.get(e["name"]) or _map_segment(store, e, self.schema) for e in entries)
        return _Committed(revision, snapshot.count, segments)

    def _rewrite_store(self, snapshot: DatabaseSnapshot, store: Path) -> _Committed:
        """Replace the contents of an existing store (not as this database last left it) with the whole snapshot."""
        old = [p for p in store.iterdir() if _SEGMENT_NAME.fullmatch(p.name)]
        written = []
        try:
            for start in range(0, snapshot.count, SEGMENT_MAX_ROWS):
                written.append(_write_segment(store, snapshot, start, min(start + SEGMENT_MAX_ROWS, snapshot.count)))
            revision = _write_manifest(store, self.schema, written)
        except BaseException:
            for entry in written:
                shutil.rmtree(store / entry["name"], ignore_errors=True)
            raise
        for p in old:
            shutil.rmtree(p, ignore_errors=True)
        return _Committed(revision, snapshot.count, tuple(_map_segment(store, e, self.schema) for e in written))

    def _create_store(self, snapshot: DatabaseSnapshot, path: Path) -> _Committed:
        """Build the store beside `path` under a temporary name, then rename it to `path` (moving a v1 file aside)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        tmp.mkdir()
        backup = None
        try:
            entries = [
                _write_segment(tmp, snapshot, start, min(start + SEGMENT_MAX_ROWS, snapshot.count))
                for start in range(0, snapshot.count, SEGMENT_MAX_ROWS)
            ]
            revision = _write_manifest(tmp, self.schema, entries)
            if path.is_file():
                backup = _free_name(path, V1_BACKUP)
                os.rename(path, backup)
            os.rename(tmp, path)  # over an empty directory too
            _fsync_dir(path.parent)
        except BaseException:
            if backup is not None and not path.exists():
                with contextlib.suppress(OSError):
                    os.rename(backup, path)
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return _Committed(revision, snapshot.count, tuple(_map_segment(path, e, self.schema) for e in entries))

    @classmethod
    def load(cls, path: str | Path, expected: DatabaseSchema | None = None, index: str = "kdtree") -> KeyframeDatabase:
        """Read a store (or a v1 file); its keyframes become earlier sessions. Refuses one whose schema differs from
        `expected`. Reads only: leftovers of an interrupted save are ignored (open_database removes them)."""
        path = Path(path)
        if path.is_dir():
            return cls._load_store(path, expected, index)
        header, arrays = _read_file(path)
        if header.get("format_version") != LEGACY_FORMAT_VERSION:
            raise SchemaMismatchError(f"database {path} has format version {header.get('format_version')}; {_READS}")
        try:
            schema = DatabaseSchema(**header["schema"])
        except (TypeError, KeyError, ValueError, DatabaseError) as exc:
            raise CorruptDatabaseError(f"database {path}: unreadable schema in its header ({exc})") from exc
        _check_arrays(path, header, schema, arrays)
        _check_schema(path, schema, expected)
        return cls(schema, index, arrays)

    @classmethod
    def _load_store(cls, store: Path, expected: DatabaseSchema | None, index: str) -> KeyframeDatabase:
        manifest = _read_manifest(store)
        schema = manifest["schema"]
        _check_schema(store, schema, expected)
        files = [(store / e["name"] / file, listed) for e in manifest["segments"] for file, listed in e["files"].items()]
        with ThreadPoolExecutor(max(1, min(VERIFY_THREADS, len(files)))) as pool:  # hashing and reads release the GIL
            for _ in pool.map(lambda checked: _check_file(*checked), files):  # the first damaged file, in store order
                pass
        db = cls(schema, index)
        segments = []
        for entry in manifest["segments"]:
            segment, rows = _load_segment(store, entry, schema)
            db._append_rows(rows)
            segments.append(segment)
        db._stored = _Stored(segments)
        db._descriptors = _BlockArray(schema.descriptor_shape, np.float32, start=db._n)
        db._clouds = _CloudArena(db._n)
        db._committed[os.path.realpath(store)] = _Committed(manifest["revision"], db._n, tuple(segments))
        db._loaded()
        return db


def open_database(path: str | Path, schema: DatabaseSchema, index: str = "kdtree") -> tuple[KeyframeDatabase, str | None]:
    """The node's start-up: load the store (or v1 file) at `path` if there is one, else an empty database; the
    message says what went unusual.

    What an interrupted save left (temporary entries beside `path` and in the store, segments its manifest does not
    list) is removed. A corrupt store or file is moved aside to `<path>.corrupt-<UTC time>` (never over an existing
    one) and an empty database is returned with a message saying so. A database of another model or preprocessing
    raises SchemaMismatchError, so a user's database is never silently replaced.
    """
    path = Path(path)
    notes = []
    if _roll_forward_conversion(path):
        notes.append(f"finished converting {path} to a directory store (an earlier save was interrupted)")
    removed = _remove_leftovers(path)
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return KeyframeDatabase(schema, index), _joined(notes, removed, path)
    try:
        db = KeyframeDatabase.load(path, schema, index)
    except CorruptDatabaseError as exc:
        aside = _move_aside(path)
        notes.append(f"{exc}; moved it to {aside} and started an empty database")
        return KeyframeDatabase(schema, index), _joined(notes, removed, path)
    if path.is_dir():
        listed = {s.entry["name"] for s in db._stored.segments}
        removed += _remove_entries(path, lambda name: name.startswith(".") and name.endswith(".tmp"))
        removed += _remove_entries(path, lambda name: bool(_SEGMENT_NAME.fullmatch(name)) and name not in listed)
    return db, _joined(notes, removed, path)


# ---- store helpers -----------------------------------------------------------------------------------------------

_READS = f"this build reads version {LEGACY_FORMAT_VERSION} (a single file) and {FORMAT_VERSION} (a directory store)"


def _check_schema(path: Path, schema: DatabaseSchema, expected: DatabaseSchema | None) -> None:
    if expected is not None and schema != expected:
        raise SchemaMismatchError(f"database {path} was built by {schema.describe()}; this node runs {expected.describe()}")


def _segment_files(schema: DatabaseSchema, count: int, points: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """A segment's files: name -> (array shape, dtype)."""
    files = {f"{name}.npy": ((count, *shape), np.dtype(dtype)) for name, (shape, dtype) in _segment_layout(schema).items()}
    files["clouds.npy"] = ((points, 3), np.dtype(CLOUD_DTYPE))
    return files


def _segments_to_merge(entries: list[dict]) -> list[dict]:
    """The newest COMPACT_FANOUT segments when they are of one size tier and fit SEGMENT_MAX_ROWS together, else []."""
    tail = entries[-COMPACT_FANOUT:]
    tiers = {_tier(e["count"]) for e in tail}
    if len(tail) < COMPACT_FANOUT or len(tiers) > 1 or sum(e["count"] for e in tail) > SEGMENT_MAX_ROWS:
        return []
    return tail


def _tier(count: int) -> int:
    """A segment's size tier: 0 for 1-7 keyframes, 1 for 8-63, 2 for 64-511, ... (COMPACT_FANOUT = 8)."""
    tier = 0
    while count >= COMPACT_FANOUT:
        count //= COMPACT_FANOUT
        tier += 1
    return tier


def _write_segment(store: Path, snapshot: DatabaseSnapshot, start: int, end: int) -> dict:
    """Write the snapshot's keyframes [start, end) as a segment of `store` (temporary name, fsync, rename); its entry."""
    name = f"seg-{start:09d}-{end:09d}-{secrets.token_hex(4)}"
    tmp = store / f".{name}.tmp"
    tmp.mkdir()
    try:
        sizes = snapshot.rows["cloud_sizes"][start:end]
        points = int(np.maximum(sizes, 0).sum())
        files = {}
        for file, (shape, dtype) in _segment_files(snapshot.owner.schema, end - start, points).items():
            array = file.removesuffix(".npy")
            if array == "descriptors":
                chunks: Iterable[np.ndarray] = snapshot.descriptor_chunks(start, end)
            elif array == "clouds":
                chunks = snapshot.cloud_chunks(start, end)
            else:
                chunks = [snapshot.rows[array][start:end]]
            files[file] = _write_npy(tmp / file, shape, dtype, chunks)
        _fsync_dir(tmp)
        os.rename(tmp, store / name)
        _fsync_dir(store)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"name": name, "first": start, "count": end - start, "points": points, "files": files}


def _write_npy(path: Path, shape: tuple[int, ...], dtype: np.dtype, chunks: Iterable[np.ndarray]) -> dict:
    """Stream `chunks` into a new .npy file of `shape` and fsync it; its size and sha256 (computed while writing)."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                                                  "shape": tuple(shape)})
    digest = hashlib.sha256(header.getvalue())
    size = len(header.getvalue())
    with open(path, "xb") as f:
        f.write(header.getvalue())
        for chunk in chunks:
            flat = np.ascontiguousarray(chunk, dtype=dtype).reshape(-1).view(np.uint8)
            for part in range(0, flat.size, _READ_CHUNK):
                piece = flat[part : part + _READ_CHUNK]
                f.write(piece)
                digest.update(piece)
            size += flat.size
        f.flush()
        os.fsync(f.fileno())
    expected = len(header.getvalue()) + int(np.prod(shape)) * dtype.itemsize
    if size != expected:  # a bug, never a user's mistake: refuse to commit a segment that does not match its header
        raise DatabaseError(f"internal error writing {path}: {size} bytes written, {expected} expected")
    return {"bytes": size, "sha256": digest.hexdigest()}


def _write_manifest(store: Path, schema: DatabaseSchema, entries: list[dict]) -> str:
    """Replace the store's manifest atomically (the commit point); the new revision."""
    revision = secrets.token_hex(8)
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "revision": revision,
        "saved_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "schema": asdict(schema),
        "count": sum(e["count"] for e in entries),
        "points": sum(e["points"] for e in entries),
        "segments": entries,
    }
    with atomic_write(store / MANIFEST) as f:
        f.write(json.dumps(manifest, indent=1).encode())
    return revision


def _read_manifest(store: Path) -> dict:
    """The store's manifest, checked: format, version, schema (as a DatabaseSchema), contiguous segment entries."""
    path = store / MANIFEST
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatabaseError(f"{store} is a directory but not a keyframe store (no {MANIFEST})") from None
    except OSError as exc:
        raise DatabaseError(f"cannot open keyframe store manifest {path}: {exc.strerror}") from exc
    try:
        manifest = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptDatabaseError(f"{path} is a damaged keyframe store manifest ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise CorruptDatabaseError(f"{path} is not a keyframe store manifest (no format name)")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise SchemaMismatchError(f"database {store} has format version {manifest.get('format_version')}; {_READS}")
    try:
        manifest["schema"] = DatabaseSchema(**manifest["schema"])
        entries, n = manifest["segments"], 0
        for entry in entries:
            if not _SEGMENT_NAME.fullmatch(entry["name"]) or entry["first"] != n or entry["count"] < 1 or entry["points"] < 0:
                raise ValueError(f"segment entry {entry.get('name')!r} is not the next chunk after keyframe {n}")
            wanted = _segment_files(manifest["schema"], entry["count"], entry["points"])
            if set(entry["files"]) != set(wanted) or not all(isinstance(f["bytes"], int) for f in entry["files"].values()):
                raise ValueError(f"segment {entry['name']} lists files {sorted(entry['files'])}, not {sorted(wanted)}")
            n += entry["count"]
        if manifest["count"] != n or not isinstance(manifest["revision"], str):
            raise ValueError(f"count {manifest['count']} but the segments hold {n} keyframes")
    except (TypeError, KeyError, ValueError, AttributeError, DatabaseError) as exc:
        raise CorruptDatabaseError(f"{path}: damaged manifest ({type(exc).__name__}: {exc})") from exc
    return manifest


def _load_segment(store: Path, entry: dict, schema: DatabaseSchema) -> tuple[_Segment, dict[str, np.ndarray]]:
    """A listed segment whose files were checked: mapped descriptors and clouds, the other arrays read."""
    rows = {}
    for file, (shape, dtype) in _segment_files(schema, entry["count"], entry["points"]).items():
        path = store / entry["name"] / file
        rows[file.removesuffix(".npy")] = _open_npy(path, shape, dtype, mmap=file in ("descriptors.npy", "clouds.npy"))
    sizes = rows.pop("cloud_sizes")
    if (sizes < -1).any() or np.maximum(sizes, 0).sum() != entry["points"]:
        raise CorruptDatabaseError(f"{store / entry['name'] / 'cloud_sizes.npy'}: cloud sizes do not add up to {entry['points']}")
    rows["cloud_sizes"] = sizes
    return _Segment(entry, rows.pop("descriptors"), rows.pop("clouds"), _offsets(sizes)), rows


def _map_segment(store: Path, entry: dict, schema: DatabaseSchema) -> _Segment:
    """A segment this process just wrote, memory-mapped (its checksums were computed while writing it)."""
    files = _segment_files(schema, entry["count"], entry["points"])
    seg = store / entry["name"]
    arrays = {name: _open_npy(seg / f"{name}.npy", *files[f"{name}.npy"], mmap=True) for name in ("descriptors", "clouds")}
    sizes = _open_npy(seg / "cloud_sizes.npy", *files["cloud_sizes.npy"], mmap=False)
    return _Segment(entry, arrays["descriptors"], arrays["clouds"], _offsets(sizes))


def _offsets(sizes: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.maximum(sizes, 0))]).astype(np.int64)


def _check_file(path: Path, listed: dict) -> None:
    """The file has the size and sha256 its manifest entry lists (read in chunks: page cache, not process memory)."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise CorruptDatabaseError(f"keyframe store file {path} is missing") from None
    except OSError as exc:
        raise DatabaseError(f"cannot open keyframe store file {path}: {exc.strerror}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        if size != listed["bytes"]:
            raise CorruptDatabaseError(f"keyframe store file {path} has {size} bytes, its manifest lists {listed['bytes']} "
                                       "(truncated or damaged)")
        digest, buffer = hashlib.sha256(), bytearray(_HASH_CHUNK)  # one small buffer: no large allocations kept
        view = memoryview(buffer)
        while got := f.readinto(buffer):
            digest.update(view[:got])
    if digest.hexdigest() != listed.get("sha256"):
        raise CorruptDatabaseError(f"keyframe store file {path}: checksum mismatch, its contents are damaged")


def _open_npy(path: Path, shape: tuple[int, ...], dtype: np.dtype, mmap: bool) -> np.ndarray:
    """A segment's .npy file as a plain (read-only when mapped) array of exactly `shape` and `dtype`."""
    try:
        array = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise CorruptDatabaseError(f"keyframe store file {path} is damaged ({type(exc).__name__}: {exc})") from exc
    if array.dtype != dtype or array.shape != shape:
        raise CorruptDatabaseError(f"keyframe store file {path} should hold {dtype} {shape}, found {array.dtype} {array.shape}")
    return np.asarray(array)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _looks_like_v1(path: Path) -> bool:
    """A zip holding a `header` member: a v1 database (perhaps damaged), safe to convert rather than a stranger's file."""
    try:
        with zipfile.ZipFile(path) as z:
            return "header.npy" in z.namelist()
    except (zipfile.BadZipFile, OSError):
        return False


def _free_name(path: Path, suffix: str) -> Path:
    """`<path><suffix>`, or with -1, -2, ... appended: the first name not taken."""
    for n in range(1000):
        candidate = path.with_name(f"{path.name}{suffix}" + (f"-{n}" if n else ""))
        if not os.path.lexists(candidate):
            return candidate
    raise DatabaseError(f"could not find a free name for {path.name}{suffix}: too many taken")


def _roll_forward_conversion(path: Path) -> bool:
    """Finish a v1 conversion killed between its two renames: `path` gone, its backup there, the new store complete
    beside it under its temporary name. True when it did."""
    if os.path.lexists(path) or not path.with_name(path.name + V1_BACKUP).is_file() or not path.parent.is_dir():
        return False
    built = [p for p in path.parent.glob(f".{glob.escape(path.name)}.*.tmp") if (p / MANIFEST).is_file()]
    if not built:
        return False
    os.rename(max(built, key=lambda p: p.stat().st_mtime), path)
    _fsync_dir(path.parent)
    return True


def _remove_leftovers(path: Path) -> list[str]:
    """Remove `.<name>.*.tmp` beside `path` (what an interrupted save there left); the names removed."""
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}."
    return _remove_entries(path.parent, lambda name: name.startswith(prefix) and name.endswith(".tmp"))


def _remove_entries(folder: Path, doomed: Callable[[str], bool]) -> list[str]:
    """Remove the entries of `folder` whose names `doomed` picks (folders with their contents); the names removed."""
    removed = []
    for p in folder.iterdir():
        if doomed(p.name):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            removed.append(p.name)
    return removed


def _joined(notes: list[str], removed: list[str], path: Path) -> str | None:
    if removed:
        notes.append(f"removed what an interrupted save left at {path}: {', '.join(sorted(removed))}")
    return "; ".join(notes) or None


# ---- v1 file helpers ---------------------------------------------------------------------------------------------


def _read_file(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below; open errors are not corruption
    except OSError as exc:
        raise DatabaseError(f"cannot open keyframe database {path}: {exc.strerror}") from exc
    with f:
        if f.read(len(ZIP_MAGIC)) != ZIP_MAGIC:
            raise CorruptDatabaseError(f"{path} is not a keyframe database (no zip header: empty, truncated or another file)")
        f.seek(0)
        try:
            with np.load(f, allow_pickle=False) as z:
                members = {name: z[name] for name in z.files}
            header = json.loads(members.pop("header").tobytes()) if "header" in members else None
        except (zipfile.BadZipFile, zlib.error, ValueError, EOFError, OSError) as exc:
            raise CorruptDatabaseError(f"{path} is a damaged keyframe database ({type(exc).__name__}: {exc})") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise CorruptDatabaseError(f"{path} is not a keyframe database (no header naming the format)")
    return header, members


def _check_arrays(path: Path, header: dict, schema: DatabaseSchema, arrays: dict[str, np.ndarray]) -> None:
    """Every array present with the layout the schema and count promise, and the checksum over them intact."""
    n = header.get("count")
    layout = _layout(schema)
    for name, (row_shape, dtype) in layout.items():
        a = arrays.get(name)
        if a is None or a.dtype != dtype or a.shape != (n, *row_shape):
            found = "missing" if a is None else f"{a.dtype} {a.shape}"
            wanted = f"{np.dtype(dtype)} {(n, *row_shape)}"
            raise CorruptDatabaseError(f"database {path}: array {name!r} should be {wanted}, found {found}")
    if _digest({name: arrays[name] for name in layout}) != header.get("sha256"):
        raise CorruptDatabaseError(f"database {path}: checksum mismatch, its contents are damaged")


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _move_aside(path: Path) -> Path:
    """Rename `path` (a file or a store directory) to `<path>.corrupt-<UTC time>[-n]`, never replacing anything."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1000):
        aside = path.with_name(f"{path.name}.corrupt-{stamp}" + (f"-{n}" if n else ""))
        if path.is_dir():  # no hard links to directories: rename, having checked the name is free
            if os.path.lexists(aside):
                continue
            os.rename(path, aside)
            return aside
        try:
            os.link(path, aside)
        except FileExistsError:
            continue
        except OSError:  # no hard links on this filesystem: rename, having checked the name is free
            if aside.exists():
                continue
            os.rename(path, aside)
            return aside
        os.unlink(path)
        return aside
    raise DatabaseError(f"could not move corrupt database {path} aside: too many {path.name}.corrupt-{stamp}* files")


# ---- argument checks -------------------------------------------------------------------------------------------


def _finite_array(value: np.ndarray, name: str, dtype: type = np.float32) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise DatabaseError(f"{name} is not a numeric array ({exc})") from exc
    if not np.isfinite(a).all():
        raise DatabaseError(f"{name} contains NaN or infinite values")
    return a


def _cloud_array(cloud: np.ndarray) -> np.ndarray:
    """A keyframe cloud as a new float16 N x 3 array, refused when float16 cannot hold it."""
    points = _finite_array(cloud, "cloud")
    if points.ndim != 2 or points.shape[1] != 3:
        raise DatabaseError(f"cloud must be an N x 3 array of points in the sensor frame, got shape {points.shape}")
    limit = float(np.finfo(CLOUD_DTYPE).max)
    if points.size and float(np.abs(points).max()) > limit:
        raise DatabaseError(f"cloud has a coordinate of {float(np.abs(points).max()):.0f} m; keyframe clouds are stored "
                            f"as float16, which holds points within {limit:.0f} m of the sensor")
    return points.astype(CLOUD_DTYPE)


def _pose_matrix(pose: np.ndarray) -> np.ndarray:
    p = _finite_array(pose, "pose", np.float64)
    if p.shape != (4, 4):
        raise DatabaseError(f"pose must be a 4x4 matrix (or None when unknown), got shape {p.shape}")
    return p


def _integer(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        unit = " (nanoseconds)" if name.endswith("_ns") else ""
        raise DatabaseError(f"{name} must be an integer{unit}, got {type(value).__name__} {value!r}")
    return int(value)
