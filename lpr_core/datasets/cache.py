"""Prepared samples cached on disk, keyed by the preprocessing digest, so epochs do not redo ground removal,
sampling (or the simulator's ray casting) for every scan.

    cache = PreparedCache(root, model)          # root/<preprocessing digest>/<sequence>/<index>.npz
    prepared = cache.get(sequence, i)           # model.prepare(sequence.scan(i)), computed once

Files are written atomically; an unreadable one is recomputed and rewritten (the cache is derived data).
"""

from __future__ import annotations

import hashlib
import os
import re
import zipfile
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


class PreparedCache:
    def __init__(self, root: Path, model: DescriptorModel) -> None:
        self.model = model
        self.root = Path(root) / model.preprocessing.digest()

    def path(self, sequence: PlaceSequence, index: int) -> Path:
        return self.root / _slug(sequence.cache_key) / f"{index:07d}.npz"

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
