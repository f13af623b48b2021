"""Keyframe database: exact k-nearest search over keys, full descriptors for re-ranking, sessions, atomic files.

Each keyframe stores a search key (the float32 vector searched: Scan Context's ring key, or a learned model's
whole descriptor), the full descriptor (float32, the schema's fixed shape), its keyframe id, its stamp in integer
nanoseconds (as `Scan.stamp_ns`), its pose (4x4, NaN when unknown) and the session it was added in. Keyframes loaded
from a file belong to earlier sessions and are always eligible; `before_stamp_ns` excludes only the current session's
recent keyframes, so a second drive (or the same bag replayed, stamps and all) finds loops against the first at once.

File: an uncompressed .npz (a zip, CRC per member) holding the arrays and a JSON header (schema, format version,
count, sha256 of the arrays); read with allow_pickle=False, written atomically (temporary file, fsync, os.replace).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lpr_core.errors import ConfigError, DatabaseError
from lpr_core.files import atomic_write

FORMAT_NAME = "lpr_ros keyframe database"
FORMAT_VERSION = 1
INDEXES = ("kdtree", "scan")  # the search index; both give exact answers (see KeyframeDatabase)
MIN_TAIL = 256  # keyframes scanned exactly before the first KD-tree is built
TAIL_FRACTION = 0.1  # rebuild once the unindexed tail exceeds this fraction of the indexed keyframes
DESCRIPTOR_BLOCK = 1024  # descriptors live in blocks of this many rows, so growing never copies them
ZIP_MAGIC = b"PK\x03\x04"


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


class _GrowingArray:
    """Rows appended in amortised O(1) by doubling one contiguous buffer; `view()` is the filled part."""

    def __init__(self, row_shape: tuple[int, ...], dtype: type, initial: np.ndarray | None = None) -> None:
        self._n = 0 if initial is None else len(initial)
        self._buf = np.empty((max(64, self._n), *row_shape), dtype=dtype)
        if initial is not None:
            self._buf[: self._n] = initial

    def append(self, row: np.ndarray | int) -> None:
        if self._n == len(self._buf):
            grown = np.empty((2 * len(self._buf), *self._buf.shape[1:]), dtype=self._buf.dtype)
            grown[: self._n] = self._buf
            self._buf = grown
        self._buf[self._n] = row
        self._n += 1

    def view(self) -> np.ndarray:
        return self._buf[: self._n]


class _BlockArray:
    """Rows kept in fixed-size blocks, so appending never copies what is stored (100k Scan Contexts are ~0.5 GB)."""

    def __init__(self, row_shape: tuple[int, ...], dtype: type, initial: np.ndarray | None = None) -> None:
        self._row_shape, self._dtype = row_shape, dtype
        self._blocks: list[np.ndarray] = []
        self._n = 0 if initial is None else len(initial)
        for start in range(0, self._n, DESCRIPTOR_BLOCK):
            chunk = initial[start : start + DESCRIPTOR_BLOCK]
            self._blocks.append(np.empty((DESCRIPTOR_BLOCK, *row_shape), dtype=dtype))
            self._blocks[-1][: len(chunk)] = chunk

    def append(self, row: np.ndarray) -> None:
        if self._n % DESCRIPTOR_BLOCK == 0:
            self._blocks.append(np.empty((DESCRIPTOR_BLOCK, *self._row_shape), dtype=self._dtype))
        self._blocks[-1][self._n % DESCRIPTOR_BLOCK] = row
        self._n += 1

    def __getitem__(self, i: int) -> np.ndarray:
        return self._blocks[i // DESCRIPTOR_BLOCK][i % DESCRIPTOR_BLOCK]

    def view(self) -> np.ndarray:
        """All rows as one new contiguous array."""
        return np.concatenate([*self._blocks, np.empty((0, *self._row_shape), self._dtype)])[: self._n]


def _layout(schema: DatabaseSchema) -> dict[str, tuple[tuple[int, ...], type]]:
    """The per-keyframe arrays, in memory and in the file: name -> (row shape, dtype)."""
    return {
        "keys": ((schema.key_dim,), np.float32),
        "descriptors": (schema.descriptor_shape, np.float32),
        "keyframe_ids": ((), np.int64),
        "stamps_ns": ((), np.int64),
        "poses": ((4, 4), np.float64),  # NaN when unknown
        "sessions": ((), np.int64),
    }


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
        """An empty database, or (from `load`) one holding `arrays` as keyframes of earlier sessions."""
        if index not in INDEXES:
            raise ConfigError(f"unknown database index {index!r}; choose from {', '.join(INDEXES)}")
        self.schema = schema
        self.index = index
        initial = arrays or {}
        self._rows = {
            name: (_BlockArray if name == "descriptors" else _GrowingArray)(shape, dtype, initial.get(name))
            for name, (shape, dtype) in _layout(schema).items()
        }
        self._n = self._n_loaded = len(initial.get("keys", ()))  # rows [0, _n_loaded): earlier sessions
        self._session = int(arrays["sessions"].max()) + 1 if self._n else 0
        keys = self._rows["keys"].view()
        self._sq_norms = _GrowingArray((), np.float32, np.einsum("ij,ij->i", keys, keys))  # for the scan
        self._max_sq_norm = float(self._sq_norms.view().max(initial=0.0))
        self._stamps_sorted = True  # current-session stamps non-decreasing: the eligible rows are a prefix
        self._tree: cKDTree | None = None
        self._n_indexed = 0
        if self._n and index == "kdtree":
            self._rebuild_index()

    def __len__(self) -> int:
        return self._n

    @property
    def session(self) -> int:
        """The current session number (0 for a new database; one more than the newest session in a loaded file)."""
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
    ) -> int:
        """Store a keyframe of the current session; key defaults to descriptor.ravel(). Returns its index."""
        descriptor = _finite_array(descriptor, "descriptor")
        if descriptor.shape != self.schema.descriptor_shape:
            expected = self.schema.descriptor_shape
            raise DatabaseError(f"descriptor has shape {descriptor.shape}; this database ({self.schema.model}) stores {expected}")
        row = {
            "keys": self._check_key(descriptor.ravel() if key is None else key),
            "descriptors": descriptor,
            "keyframe_ids": _integer(keyframe_id, "keyframe_id"),
            "stamps_ns": _integer(stamp_ns, "stamp_ns"),
            "poses": np.full((4, 4), np.nan) if pose is None else _pose_matrix(pose),
            "sessions": self._session,
        }
        if self._n > self._n_loaded and row["stamps_ns"] < self._rows["stamps_ns"].view()[-1]:
            self._stamps_sorted = False
        for name, value in row.items():
            self._rows[name].append(value)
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

    def query(self, key: np.ndarray, k: int, before_stamp_ns: int | None = None) -> list[Match]:
        """The k nearest eligible keyframes by key, nearest first (ties by index); fewer only when fewer are eligible.

        Eligible: keyframes of earlier sessions, and current-session keyframes stamped strictly before
        `before_stamp_ns` (all of them when it is None). Distances are Euclidean, computed in float64.
        """
        q = self._check_key(key)
        k = _integer(k, "k")
        if k < 1:
            raise DatabaseError(f"k must be at least 1, got {k}")
        end, mask = self._eligible(before_stamp_ns)
        candidates = np.concatenate([self._search_tree(q, k, end, mask), self._scan(q, k, self._n_indexed, end, mask)])
        distances = np.linalg.norm(self._rows["keys"].view()[candidates].astype(np.float64) - q.astype(np.float64), axis=1)
        order = np.lexsort((candidates, distances))[:k]
        ids, stamps = self._rows["keyframe_ids"].view(), self._rows["stamps_ns"].view()
        nearest = zip(candidates[order], distances[order], strict=True)
        return [Match(int(i), int(ids[i]), int(stamps[i]), float(d)) for i, d in nearest]

    def _eligible(self, before_stamp_ns: int | None) -> tuple[int, np.ndarray | None]:
        """(end, mask): rows from `end` on are ineligible; below it, those where mask is True (all when mask is None)."""
        if before_stamp_ns is None:
            return self._n, None
        before = _integer(before_stamp_ns, "before_stamp_ns")
        stamps = self._rows["stamps_ns"].view()
        if self._stamps_sorted:
            return self._n_loaded + int(np.searchsorted(stamps[self._n_loaded :], before, side="left")), None
        mask = stamps < before
        mask[: self._n_loaded] = True
        return self._n, mask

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
        index = self._check_index(index)
        return self._rows["descriptors"][index].copy()

    def descriptors(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """The full descriptors at `indices`, stacked: (len(indices), *descriptor_shape)."""
        out = np.empty((len(indices), *self.schema.descriptor_shape), dtype=np.float32)
        for j, index in enumerate(indices):
            index = self._check_index(index)
            out[j] = self._rows["descriptors"][index]
        return out

    def key(self, index: int) -> np.ndarray:
        """A copy of the search key stored at `index`."""
        return self._rows["keys"].view()[self._check_index(index)].copy()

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

    def save(self, path: str | Path) -> None:
        """Write the database atomically: on any failure the previous file at `path` is left as it was."""
        path = Path(path)
        arrays = {name: rows.view() for name, rows in self._rows.items()}
        header = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "schema": asdict(self.schema),
            "count": self._n,
            "sha256": _digest(arrays),
        }
        header_bytes = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
        try:
            with atomic_write(path) as f:
                np.savez(f, header=header_bytes, **arrays)
        except OSError as exc:
            raise DatabaseError(f"could not save keyframe database {path}: {exc}; any previous file there is unchanged") from exc

    @classmethod
    def load(cls, path: str | Path, expected: DatabaseSchema | None = None, index: str = "kdtree") -> KeyframeDatabase:
        """Read a saved database; its keyframes become earlier sessions. Refuses a file whose schema differs from `expected`."""
        path = Path(path)
        header, arrays = _read_file(path)
        if header.get("format_version") != FORMAT_VERSION:
            version = header.get("format_version")
            raise SchemaMismatchError(f"database {path} has format version {version}; this build reads version {FORMAT_VERSION}")
        try:
            schema = DatabaseSchema(**header["schema"])
        except (TypeError, KeyError, ValueError, DatabaseError) as exc:
            raise CorruptDatabaseError(f"database {path}: unreadable schema in its header ({exc})") from exc
        _check_arrays(path, header, schema, arrays)
        if expected is not None and schema != expected:
            raise SchemaMismatchError(f"database {path} was built by {schema.describe()}; this node runs {expected.describe()}")
        return cls(schema, index, arrays)


def open_database(path: str | Path, schema: DatabaseSchema, index: str = "kdtree") -> tuple[KeyframeDatabase, str | None]:
    """The node's start-up: load `path` if it exists, else an empty database; the message says what went unusual.

    A corrupt or truncated file is moved aside to `<path>.corrupt-<UTC time>` (never over an existing file) and an
    empty database is returned with a message saying so. A file of another model or preprocessing raises
    SchemaMismatchError, so a user's database is never silently replaced.
    """
    path = Path(path)
    if not path.exists():
        return KeyframeDatabase(schema, index), None
    if not path.is_file():
        raise DatabaseError(f"database path {path} exists but is not a file")
    try:
        return KeyframeDatabase.load(path, schema, index), None
    except CorruptDatabaseError as exc:
        aside = _move_aside(path)
        return KeyframeDatabase(schema, index), f"{exc}; moved it to {aside} and started an empty database"


# ---- file helpers ------------------------------------------------------------------------------------------------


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
    """Rename `path` to `<path>.corrupt-<UTC time>[-n]`, never replacing an existing file (link, then unlink)."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1000):
        aside = path.with_name(f"{path.name}.corrupt-{stamp}" + (f"-{n}" if n else ""))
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
