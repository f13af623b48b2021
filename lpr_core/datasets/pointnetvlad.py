"""The PointNetVLAD benchmark layout (mikacuy/pointnetvlad): a root whose run folders (up to two levels down, e.g.
`benchmark_datasets/oxford/<run>/`) each hold a submap folder of float64 .bin files and its CSV of
`timestamp,northing,easting` rows (file name = timestamp):

    oxford/<run>/pointcloud_20m/<timestamp>.bin             + pointcloud_locations_20m.csv             (test)
    oxford/<run>/pointcloud_20m_10overlap/<timestamp>.bin   + pointcloud_locations_20m_10overlap.csv   (training)
    inhouse_datasets/<run>/pointcloud_25m_25/...            + pointcloud_centroids_25.csv              (test)
    inhouse_datasets/<run>/pointcloud_25m_10/...            + pointcloud_centroids_10.csv              (training)

Each run is one PlaceSequence; all runs of a root share one group (their positions are in one map frame), so a
query of one run finds its place in another (the benchmark's protocol). Positions: x = northing, y = easting,
z = 0, no rotation (the CSV has none). Stamps: the timestamps (Oxford's are microseconds; the digit count
decides, as for PCD file names). Rows whose .bin is missing are left out.

Submaps are 4096 points, ground removed, centred on their centroid and scaled so that the mean distance to it is
0.5 (generate_submaps.m); the scale in metres is not stored. Points are multiplied by the `scale_m` option
(default 25, about metres for Oxford's 20 m submaps) so that the models' metric preprocessing (range crop,
normalisation by max_range_m) keeps them; `scale_m: 1` gives the stored coordinates.
Options: `submaps` (folder name; default the test set: pointcloud_20m or pointcloud_25m_25, else the only one),
`scale_m`.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.datasets.base import PlaceSequence
from lpr_core.datasets.pcd_folder import stamp_from_name
from lpr_core.errors import ConfigError, FileFormatError
from lpr_core.scan import Scan

OPTIONS = ("submaps", "scale_m")
TEST_SUBMAPS = ("pointcloud_20m", "pointcloud_25m_25")
DEFAULT_SCALE_M = 25.0


def csv_for(run: Path, submaps: str) -> Path:
    """The CSV that locates the submaps of folder `submaps` in a run: pointcloud_locations_<X>.csv for
    pointcloud_<X>, or pointcloud_centroids_<last part>.csv (the inhouse runs)."""
    suffix = submaps.removeprefix("pointcloud_")
    for name in (f"pointcloud_locations_{suffix}.csv", f"pointcloud_centroids_{suffix.rsplit('_', 1)[-1]}.csv"):
        if (run / name).is_file():
            return run / name
    raise FileFormatError(f"{run}: no CSV for {submaps}/ (pointcloud_locations_{suffix}.csv or "
                          f"pointcloud_centroids_{suffix.rsplit('_', 1)[-1]}.csv)")


def _submap_folders(run: Path) -> list[str]:
    """Submap folders of a run that have their CSV."""
    out = []
    for folder in sorted(p for p in run.glob("pointcloud_*") if p.is_dir()):
        try:
            csv_for(run, folder.name)
        except FileFormatError:
            continue
        out.append(folder.name)
    return out


def run_folders(root: Path) -> list[Path]:
    """Run folders at most two levels below root (or root itself when it is one run), sorted."""
    if not root.is_dir():
        return []
    if _submap_folders(root):
        return [root]
    found = []
    for child in sorted(p for p in root.iterdir() if p.is_dir()):
        if _submap_folders(child):
            found.append(child)
        else:
            found += [g for g in sorted(p for p in child.iterdir() if p.is_dir()) if _submap_folders(g)]
    return found


def matches(spec: str) -> bool:
    return bool(run_folders(Path(spec)))


def read_locations(path: Path) -> list[tuple[str, float, float]]:
    """(timestamp text, northing, easting) rows of a PointNetVLAD CSV."""
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise FileFormatError(f"cannot read {path}: {exc.strerror or exc}") from exc
    out = []
    for lineno, row in enumerate(rows, start=2):
        try:
            out.append((str(row["timestamp"]).strip(), float(row["northing"]), float(row["easting"])))
        except (KeyError, TypeError, ValueError) as exc:
            raise FileFormatError(f"{path}:{lineno}: expected columns timestamp,northing,easting ({exc})") from exc
    return out


class PointNetVladRun(PlaceSequence):
    def __init__(self, run: Path, submaps: str, group: str, scale_m: float) -> None:
        folder = run / submaps
        rows = [r for r in read_locations(csv_for(run, submaps)) if (folder / f"{r[0]}.bin").is_file()]
        if not rows:
            raise FileFormatError(f"{folder}: none of the submaps its CSV lists exists")
        stamps = [stamp_from_name(r[0]) for r in rows]
        if any(s is None for s in stamps):
            stamps = [int(i * 1e9) for i in range(len(rows))]  # not timestamps: keep the CSV's order, 1 s apart
        order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
        self.files = [folder / f"{rows[k][0]}.bin" for k in order]
        self.stamps_ns = np.asarray(stamps, dtype=np.int64)[order]
        self.poses = np.tile(np.eye(4), (len(rows), 1, 1))
        self.poses[:, 0, 3] = [rows[k][1] for k in order]
        self.poses[:, 1, 3] = [rows[k][2] for k in order]
        self.scale_m = scale_m
        self.name = f"pointnetvlad:{folder.resolve()}#{len(rows)}"  # the prepared cache's key
        self.group = group

    def scan(self, i: int) -> Scan:
        path = self.files[i]
        try:
            raw = np.fromfile(path, dtype="<f8")
        except OSError as exc:
            raise FileFormatError(f"cannot read {path}: {exc.strerror or exc}") from exc
        if raw.size == 0 or raw.size % 3:
            raise FileFormatError(f"{path}: {raw.size} float64 values is not a whole number of x, y, z points")
        points = (raw.reshape(-1, 3) * self.scale_m).astype(np.float32)
        return Scan(points, stamp_ns=int(self.stamps_ns[i]), frame_id="submap")


def open(spec: str, poses: str, options: dict[str, Any]) -> list[PlaceSequence]:
    if poses != "gt":
        raise ConfigError(f"{spec}: PointNetVLAD runs carry their positions; --poses {poses} applies to bags")
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown pointnetvlad option(s) {', '.join(unknown)}; known: {', '.join(OPTIONS)}")
    scale_m = float(options.get("scale_m", DEFAULT_SCALE_M))
    if not scale_m > 0:
        raise ConfigError(f"pointnetvlad option scale_m must be positive, got {scale_m}")
    root = Path(spec)
    group = f"pointnetvlad:{root.resolve()}"
    out: list[PlaceSequence] = []
    for run in run_folders(root):
        available = _submap_folders(run)
        submaps = options.get("submaps")
        if submaps is None:
            tests = [s for s in TEST_SUBMAPS if s in available]
            if not tests and len(available) > 1:
                raise ConfigError(f"{run} has several submap folders ({', '.join(available)}): choose one with the "
                                  "pointnetvlad option submaps")
            submaps = tests[0] if tests else available[0]
        elif submaps not in available:
            continue  # this run lacks the chosen set (e.g. partial runs without test submaps)
        out.append(PointNetVladRun(run, str(submaps), group, scale_m))
    if not out:
        raise FileFormatError(f"{spec}: no run has submap folder {options.get('submaps')!r}")
    return out
