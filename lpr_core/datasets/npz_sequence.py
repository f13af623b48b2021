"""An npz keyframe sequence (../shared/data/real/sequences/*.npz): per keyframe k (six digits) `xyz_k` (float16,
metres, sensor frame) and `intensity_k`, plus `poses` (N x 4 x 4), `stamps` (N, seconds) and `sensor`.

Options: `split` = "first" or "second" keeps the first or second half in time (two sessions of one place, for
multi-session tests: both halves share the group, so cross-session revisits count as positives).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.scan import Scan


def matches(spec: str) -> bool:
    return spec.endswith(".npz") and Path(spec).is_file()


class NpzSequence(PlaceSequence):
    def __init__(self, path: Path, split: str | None = None) -> None:
        try:
            self.archive = np.load(path, allow_pickle=False)
            poses = np.asarray(self.archive["poses"], dtype=np.float64)
            stamps = np.asarray(self.archive["stamps"], dtype=np.float64)
        except (OSError, KeyError, ValueError) as exc:
            raise FileFormatError(f"{path}: not an npz keyframe sequence (poses, stamps, xyz_000000, ...): {exc}") from exc
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(stamps) != len(poses):
            raise FileFormatError(f"{path}: poses must be N x 4 x 4 with one stamp each (got {poses.shape}, {stamps.shape})")
        keep = np.arange(len(poses))
        if split is not None:
            if split not in ("first", "second"):
                raise ConfigError(f"npz option split must be 'first' or 'second', not {split!r}")
            half = len(poses) // 2
            keep = keep[:half] if split == "first" else keep[half:]
        self.keep = keep
        self.poses = poses[keep]
        self.stamps_ns = np.round(stamps[keep] * 1e9).astype(np.int64)
        self.sensor = str(self.archive["sensor"]) if "sensor" in self.archive else ""
        self.name = f"{path.stem}{'' if split is None else ':' + split}"
        self.group = f"npz:{path.resolve()}"
        self.path = path
        self.split = split

    @property
    def cache_key(self) -> str:
        return f"npz:{self.path.resolve()}{'' if self.split is None else ':' + self.split}"  # the stem alone may repeat

    def scan(self, i: int) -> Scan:
        k = int(self.keep[i])
        try:
            xyz = np.asarray(self.archive[f"xyz_{k:06d}"], dtype=np.float32)
            name = f"intensity_{k:06d}"
            intensity = np.asarray(self.archive[name], dtype=np.float32) if name in self.archive else None
        except KeyError as exc:
            raise FileFormatError(f"{self.path}: keyframe {k} has no xyz_{k:06d}") from exc
        return Scan(xyz, stamp_ns=int(self.stamps_ns[i]), frame_id=self.sensor, intensity=intensity)


def open(spec: str, poses: str, options: dict[str, Any]) -> list[PlaceSequence]:
    if poses != "gt":
        raise ConfigError(f"{spec}: npz sequences carry their poses; --poses {poses} applies to bags")
    unknown = sorted(set(options) - {"split"})
    if unknown:
        raise ConfigError(f"unknown npz option(s) {', '.join(unknown)}; known: split")
    return [NpzSequence(Path(spec), options.get("split"))]
