"""A folder of .pcd scans with a pose file, in the folder or beside it (SC-A-LOAM writes `Scans/` next to
`optimized_poses.txt` and `times.txt`).

Pose files, found in this order unless the `poses_file` option names one: `poses.tum`, one `*.tum`, `poses.txt`,
one `*poses*.txt`.
- TUM (`stamp x y z qx qy qz qw`): with one row per scan, row k is the k-th file in sorted order and gives its
  stamp; otherwise the scans' stamps come from their file names and the trajectory is interpolated there (scans
  outside it are left out and counted in `skipped`).
- KITTI style (one row-major 3x4 pose per line): with one row per scan, row k is the k-th file in sorted order;
  with more rows and files named by number (000123.pcd), the number is the row. Stamps: `times.txt` beside the
  pose file (seconds, same rows), else the file names when they are timestamps, else 0.1 s per row.
File names are timestamps when they are decimal seconds (1567410201.745) or integers of 9-11 (s), 12-14 (ms),
15-17 (us) or 18+ (ns) digits; shorter integers are frame numbers. Poses are taken as the LiDAR's, in one frame.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.geometry import read_tum
from lpr_core.io.readers import read_kitti_poses, read_pcd
from lpr_core.scan import Scan

SWEEP_S = 0.1
OPTIONS = ("poses_file",)
_NS_PER_DIGITS = ((18, 1), (15, 1_000), (12, 1_000_000), (9, 1_000_000_000))  # integer stamps: min digits -> ns per unit


def stamp_from_name(text: str) -> int | None:
    """Integer ns from a timestamp-like name (decimal seconds, or an integer in s, ms, us or ns), else None."""
    whole, dot, frac = text.partition(".")
    if not whole.isdigit() or (dot and not frac.isdigit()):
        return None
    if dot:
        return int(whole) * 1_000_000_000 + int((frac + "000000000")[:9])
    for digits, ns in _NS_PER_DIGITS:
        if len(whole) >= digits:
            return int(whole) * ns
    return None


def read_times_ns(path: Path) -> np.ndarray:
    """A times.txt (seconds, one line per pose; KITTI's or SC-A-LOAM's) -> int64 ns, exact for decimal text."""
    def parse(text: str) -> int:
        exact = stamp_from_name(text) if "." in text else None  # "12.5" exactly; "1.0e-01" and "3" through float
        return exact if exact is not None else round(float(text) * 1e9)

    try:
        return np.array([parse(t) for t in path.read_text().split()], dtype=np.int64)
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: not one number of seconds per line ({exc})") from exc


def _pcd_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() == ".pcd" and p.is_file()) if folder.is_dir() else []


def matches(spec: str) -> bool:
    return bool(_pcd_files(Path(spec)))


def find_pose_file(folder: Path, name: str | None = None) -> Path:
    """The pose file of a PCD folder (see the module docstring), or a FileFormatError listing where it looked."""
    places = (folder, folder.parent)
    if name:
        for place in (Path(name), *(p / name for p in places)):
            if place.is_file():
                return place
        raise FileFormatError(f"pose file {name!r} not found (looked as given, in {folder} and in {folder.parent})")
    for place in places:
        for pattern in ("poses.tum", "*.tum", "poses.txt", "*poses*.txt"):
            found = sorted(place.glob(pattern))
            if len(found) == 1:
                return found[0]
            if len(found) > 1:
                raise FileFormatError(f"{place} holds several pose files ({', '.join(f.name for f in found)}): "
                                      "name one with the pcd_folder option poses_file")
    raise FileFormatError(f"PCD folder {folder} has no pose file (poses.tum, *.tum, poses.txt or *poses*.txt, in the "
                          "folder or beside it): scans without poses cannot label places")


class PcdFolderSequence(PlaceSequence):
    def __init__(self, folder: Path, poses_file: str | None = None) -> None:
        self.folder = folder
        files = _pcd_files(folder)
        pose_path = find_pose_file(folder, poses_file)
        name_stamps = [stamp_from_name(f.stem) for f in files]
        if pose_path.suffix == ".tum":
            keep, stamps, poses = _from_tum(pose_path, files, name_stamps)
        else:
            keep, stamps, poses = _from_kitti(pose_path, files, name_stamps)
        self.files = [files[k] for k in keep]
        self.skipped = len(files) - len(keep)
        if not self.files:
            raise FileFormatError(f"{folder}: no scan lies within the trajectory of {pose_path}")
        self.stamps_ns, self.poses = np.asarray(stamps, dtype=np.int64), np.asarray(poses, dtype=np.float64)
        self.pose_file = pose_path
        self.name = f"pcd:{folder.resolve()}#{len(self.files)}"  # the prepared cache's key
        self.group = f"pcd:{folder.resolve()}"

    def scan(self, i: int) -> Scan:
        return dataclasses.replace(read_pcd(self.files[i]), stamp_ns=int(self.stamps_ns[i]))

    def describe(self) -> str:
        extra = f" ({self.skipped} scans outside the trajectory left out)" if self.skipped else ""
        return super().describe() + extra


def _from_tum(path: Path, files: list[Path], name_stamps: list[int | None]) -> tuple[list[int], list[int], np.ndarray]:
    from lpr_core.queueing import PoseBuffer

    stamps, poses = read_tum(path)
    if len(stamps) == len(files):
        return list(range(len(files))), list(stamps), poses
    if any(s is None for s in name_stamps):
        raise FileFormatError(f"{path} has {len(stamps)} poses for {len(files)} scans, and the scan names are not "
                              "timestamps to interpolate at: give one TUM row per scan, in sorted file order")
    steps = np.diff(np.sort(stamps))
    gap = int(np.median(steps)) if len(steps) else 0
    buffer = PoseBuffer(max_gap_ns=max(gap, 1), maxlen=len(stamps) + 1)
    for stamp, pose in zip(stamps, poses, strict=True):
        buffer.add(int(stamp), pose)
    keep, out_stamps, out_poses = [], [], []
    for k, stamp in enumerate(name_stamps):
        pose = buffer.pose_at(int(stamp))  # type: ignore[arg-type]
        if pose is not None:
            keep.append(k)
            out_stamps.append(int(stamp))  # type: ignore[arg-type]
            out_poses.append(pose)
    return keep, out_stamps, np.array(out_poses).reshape(-1, 4, 4)


def _from_kitti(path: Path, files: list[Path], name_stamps: list[int | None]) -> tuple[list[int], list[int], np.ndarray]:
    poses = read_kitti_poses(path)
    if len(poses) == len(files):
        rows = np.arange(len(files))
    elif all(f.stem.isdigit() for f in files) and all(s is None for s in name_stamps):
        rows = np.array([int(f.stem) for f in files])
        if rows.max() >= len(poses):
            raise FileFormatError(f"{path} has {len(poses)} poses but the folder holds scan {int(rows.max())}")
    else:
        raise FileFormatError(f"{path} has {len(poses)} poses for {len(files)} scans: give one row per scan (sorted "
                              "file order), or name the scans by their row number (000123.pcd)")
    times_path = path.parent / "times.txt"
    if times_path.is_file():
        times = read_times_ns(times_path)
        if len(times) != len(poses):
            raise FileFormatError(f"{times_path} has {len(times)} stamps for the {len(poses)} poses of {path}")
        stamps = list(times[rows])
    elif all(s is not None for s in name_stamps):
        stamps = list(name_stamps)  # type: ignore[arg-type]
    else:
        stamps = list(rows * round(SWEEP_S * 1e9))
    return list(range(len(files))), stamps, poses[rows]


def open(spec: str, poses: str, options: dict[str, Any]) -> list[PlaceSequence]:
    if poses != "gt":
        raise ConfigError(f"{spec}: a PCD folder carries its pose file; --poses {poses} applies to bags")
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown pcd_folder option(s) {', '.join(unknown)}; known: {', '.join(OPTIONS)}")
    return [PcdFolderSequence(Path(spec), options.get("poses_file"))]
