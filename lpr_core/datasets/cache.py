"""Prepared samples cached on disk, keyed by the preprocessing digest, so epochs do not redo ground removal,
sampling (or the simulator's ray casting) for every scan.

    cache = PreparedCache(root, model)          # root/<preprocessing digest>/<code>/<sequence>/<index>.npz
    prepared = cache.get(sequence, i)           # model.prepare(sequence.scan(i)), computed once
    cache.fill(sequences, workers=2)            # every scan of them prepared beforehand, in two processes

<code> is a hash of the source that makes the sample (the sequence's reader or the simulator, the model's prepare and
every lpr_core module they import): samples written by another version of that code are never read, so an upgrade
that changes how scans are made or prepared under the same settings does not hand out stale samples.
Files are written atomically; an unreadable one is recomputed and rewritten (the cache is derived data).
`lpr cache` lists the folders and which this version reads; `lpr cache --prune` deletes the others.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import multiprocessing
import os
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.files import atomic_write
from lpr_core.models.base import DescriptorModel
from lpr_core.preprocess import PreparedScan
from lpr_core.scan import CameraFrame


def default_cache_root() -> Path:
    """$LPR_CACHE_DIR, else ~/.cache/lpr_ros/prepared."""
    return Path(os.environ.get("LPR_CACHE_DIR") or Path.home() / ".cache" / "lpr_ros" / "prepared")


def _slug(name: str) -> str:
    readable = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[-60:]
    return f"{readable}-{hashlib.sha256(name.encode()).hexdigest()[:10]}"


def _source(module: str) -> Path | None:
    """The .py file of an lpr_core module (None for a name that is not one: a class, a missing module)."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    origin = spec.origin if spec is not None else None
    return Path(origin) if origin and origin.endswith(".py") else None


def _lpr_imports(module: str, source: Path) -> set[str]:
    """The lpr_core modules `module` names in its source: its imports anywhere (also inside functions, relative
    ones too) and module names in strings (lazy exports that resolve with importlib, as lpr_core.sim's do)."""
    package = module if source.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(source.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}".rstrip(".")
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # `from package import module`
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and re.fullmatch(r"lpr_core(\.\w+)+", node.value):
            names.add(node.value)
    return {n for n in names if n.startswith("lpr_core.") and _source(n) is not None}


@functools.cache
def code_version(*modules: str) -> str:
    """A short hash of the source of `modules` and of every lpr_core module they import, transitively."""
    sources: dict[str, Path] = {}
    todo = list(modules)
    while todo:
        name = todo.pop()
        source = _source(name)
        if name in sources or source is None:
            continue
        sources[name] = source
        todo.extend(_lpr_imports(name, source) - sources.keys())
    digest = hashlib.sha256()
    for name in sorted(sources):
        digest.update(name.encode() + b"\0" + sources[name].read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def current_code_versions() -> set[str]:
    """The <code> folder names this version writes: each sequence reader's module with each model's prepare."""
    import pkgutil

    import lpr_core.datasets
    from lpr_core.models import REGISTRY, model_class

    for info in pkgutil.iter_modules(lpr_core.datasets.__path__, "lpr_core.datasets."):
        try:
            importlib.import_module(info.name)
        except ImportError:  # a reader whose optional dependency is missing writes no samples here
            continue
    readers, todo = set(), list(PlaceSequence.__subclasses__())
    while todo:
        cls = todo.pop()
        readers.add(cls.__module__)
        todo.extend(cls.__subclasses__())
    prepares = set()
    for name in REGISTRY:
        try:
            prepares.add(model_class(name).prepare.__module__)
        except ImportError:
            continue
    return {code_version(reader, prepare) for reader in readers for prepare in prepares}


@dataclass
class CacheFolder:
    """One `root/<preprocessing digest>/<code>` folder of a cache root (or a folder of the layout before <code>)."""

    path: Path
    current: bool  # written by this version's code: its samples are read; otherwise never read again
    sequences: int
    files: int
    bytes: int


def cache_folders(root: Path) -> tuple[list[CacheFolder], list[Path]]:
    """The cache's folders under `root`, and the entries that are not cache folders (left alone by prune)."""
    current = current_code_versions()
    folders, unknown = [], []
    for digest in sorted(Path(root).iterdir()) if Path(root).is_dir() else []:
        if not (digest.is_dir() and _DIGEST.fullmatch(digest.name)):
            unknown.append(digest)
            continue
        for child in sorted(digest.iterdir()):
            coded = child.is_dir() and _CODE.fullmatch(child.name)
            # a <code> folder, or a <sequence> folder of the layout before <code> (stale)
            if not (coded or (child.is_dir() and _SLUG.fullmatch(child.name))):
                unknown.append(child)
                continue
            files = [f for f in child.rglob("*") if f.is_file()]
            sequences = sum(1 for s in child.iterdir() if s.is_dir()) if coded else 1
            folders.append(CacheFolder(child, bool(coded) and child.name in current, sequences, len(files),
                                       sum(f.stat().st_size for f in files)))
    return folders, unknown


def prune(folders: list[CacheFolder]) -> int:
    """Delete the folders not written by this version (their samples are never read again); the bytes freed."""
    import shutil

    freed = 0
    for folder in folders:
        if not folder.current:
            shutil.rmtree(folder.path)
            freed += folder.bytes
            if not any(folder.path.parent.iterdir()):
                folder.path.parent.rmdir()
    return freed


_DIGEST = re.compile(r"[0-9a-f]{16}")
_CODE = re.compile(r"[0-9a-f]{12}")
_SLUG = re.compile(r".*-[0-9a-f]{10}")


class PreparedCache:
    def __init__(self, root: Path, model: DescriptorModel) -> None:
        self.model = model
        self.root = Path(root) / model.preprocessing.digest()
        self._prepare_module = type(model).prepare.__module__  # the module whose prepare() this model runs

    def path(self, sequence: PlaceSequence, index: int) -> Path:
        code = code_version(type(sequence).__module__, self._prepare_module)
        return self.root / code / _slug(sequence.cache_key) / f"{index:07d}.npz"

    def get(self, sequence: PlaceSequence, index: int) -> PreparedScan:
        path = self.path(sequence, index)
        if path.is_file():
            try:
                return _load(path)
            except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
                pass  # recompute below
        prepared = self.model.prepare(sequence.scan(index))
        _save(path, prepared)
        return prepared

    def fill(self, sequences: Sequence[PlaceSequence], workers: int = 1,
             done: Callable[[int], object] | None = None) -> int:
        """Prepare every scan of `sequences` that is not cached yet, in `workers` processes (forked, so the model and
        the sequences are shared, not pickled; in this process where fork is missing or workers is 1). Each scan is
        made from its seed, stamp and index alone, so the files are the same at any worker count. `done(n)` is told of
        every n scans finished (cached ones first); returns how many were prepared."""
        global _FILLING
        items = [(s, i) for s, seq in enumerate(sequences) for i in range(len(seq))]
        todo = [(s, i) for s, i in items if not self.path(sequences[s], i).is_file()]
        if done is not None and len(items) > len(todo):
            done(len(items) - len(todo))
        if workers > 1 and len(todo) > 1 and "fork" in multiprocessing.get_all_start_methods():
            _FILLING = (self, list(sequences))
            try:
                with multiprocessing.get_context("fork").Pool(min(workers, len(todo))) as pool:
                    for _ in pool.imap_unordered(_fill_one, todo, chunksize=4):
                        if done is not None:
                            done(1)
            finally:
                _FILLING = None
        else:
            for s, i in todo:
                self.get(sequences[s], i)
                if done is not None:
                    done(1)
        return len(todo)


_FILLING: tuple[PreparedCache, list[PlaceSequence]] | None = None  # what PreparedCache.fill's forked workers prepare


def _fill_one(item: tuple[int, int]) -> None:
    assert _FILLING is not None
    cache, sequences = _FILLING
    cache.get(sequences[item[0]], item[1])


def _save(path: Path, p: PreparedScan) -> None:
    arrays: dict[str, np.ndarray] = {"points": p.points, "stamp_ns": np.int64(p.stamp_ns), "scale": np.float64(p.scale),
                                     "offset": np.zeros(3) if p.offset is None else np.asarray(p.offset)}
    if p.intensity is not None:
        arrays["intensity"] = p.intensity
    if p.camera is not None:
        c = p.camera
        arrays.update(image=c.image, K=c.K, D=c.D, T_cam_lidar=c.T_cam_lidar, camera_stamp_ns=np.int64(c.stamp_ns))
    with atomic_write(path) as f:
        np.savez_compressed(f, **arrays)


def _load(path: Path) -> PreparedScan:
    with np.load(path, allow_pickle=False) as z:
        camera = None
        if "image" in z:
            camera = CameraFrame(z["image"], z["K"], z["D"], z["T_cam_lidar"], int(z["camera_stamp_ns"]))
        return PreparedScan(z["points"], z.get("intensity"), int(z["stamp_ns"]), camera,
                            float(z["scale"]), z["offset"])
