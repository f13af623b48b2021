"""Descriptors of scan files or a bag, for `lpr descriptors` (offline evaluation and training data)."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lpr_core.config import DetectorConfig
from lpr_core.errors import FileFormatError
from lpr_core.files import atomic_write, atomic_write_text
from lpr_core.io.readers import read_scan_file
from lpr_core.models import load_model
from lpr_core.scan import CameraFrame, Scan

SCAN_SUFFIXES = (".bin", ".pcd")


def expand_inputs(inputs: list[str]) -> list[Path]:
    """Files as given and the scan files inside folders, sorted; a bag directory or .db3/.mcap file stays one input."""
    paths: list[Path] = []
    for item in inputs:
        path = Path(item)
        if not path.exists():
            raise FileFormatError(f"input {path} does not exist")
        if _is_bag(path) or path.is_file():
            paths.append(path)
        else:
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES)
            if not found:
                raise FileFormatError(f"folder {path} holds no .bin or .pcd files (and is not a ROS 2 bag)")
            paths.extend(found)
    return sorted(paths, key=lambda p: str(p))


def _is_bag(path: Path) -> bool:
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix in (".db3", ".mcap")


def iter_scans(paths: list[Path], config: DetectorConfig, needs_camera: bool, topic: str | None = None
               ) -> Iterator[tuple[str, Scan]]:
    """(row name, Scan) for every scan file, and every PointCloud2 message of any bag, in order. For camera models,
    a bag's scans carry the image paired as the node pairs it, and a KITTI .bin file the image and calibration of
    the KITTI object layout beside it (../image_2/<name>.png, ../calib/<name>.txt)."""
    for path in paths:
        if _is_bag(path):
            from lpr_ros.replay import ReplaySummary, paired_scans

            summary = ReplaySummary(str(path), "")
            for scan, _ in paired_scans(path, config, needs_camera, topic, summary):
                yield f"{path}:{summary.topic}@{scan.stamp_ns}", scan
        else:
            scan = read_scan_file(path)
            if needs_camera:
                scan.camera = kitti_object_camera(path)
            yield str(path), scan


def kitti_object_camera(path: Path) -> CameraFrame | None:
    """The camera frame of a KITTI object-benchmark scan (velodyne/X.bin with image_2/X.png and calib/X.txt)."""
    root = path.parent.parent
    image_path, calib_path = root / "image_2" / f"{path.stem}.png", root / "calib" / f"{path.stem}.txt"
    if not (image_path.is_file() and calib_path.is_file()):
        return None
    import matplotlib.image

    from lpr_core.io.readers import kitti_camera, read_kitti_calib

    image = matplotlib.image.imread(image_path)
    image = (image[..., :3] * 255).round().astype(np.uint8) if image.dtype != np.uint8 else image[..., :3]
    K, T_cam_lidar = kitti_camera(read_kitti_calib(calib_path))
    return CameraFrame(np.ascontiguousarray(image), K, np.zeros(5), T_cam_lidar)


def describe_inputs(inputs: list[str], config: DetectorConfig, topic: str | None = None, batch: int = 16
                    ) -> tuple[np.ndarray, list[str]]:
    """N x D float32 descriptors (flattened) of every scan of the inputs, and the row names."""
    model = load_model(config)
    names: list[str] = []
    rows: list[np.ndarray] = []
    pending = []
    skipped = 0
    for name, scan in iter_scans(expand_inputs(inputs), config, model.needs_camera, topic):
        if model.needs_camera and scan.camera is None:
            skipped += 1
            continue
        names.append(name)
        pending.append(model.prepare(scan))
        if len(pending) >= batch:
            rows.append(model.describe(pending).reshape(len(pending), -1))
            pending = []
    if pending:
        rows.append(model.describe(pending).reshape(len(pending), -1))
    if skipped:
        print(f"warning: skipped {skipped} scan(s) without a camera image (model {model.name} needs one: a bag with "
              "image and camera_info topics, or KITTI object files with image_2/ and calib/)", file=sys.stderr)
    if not rows:
        raise FileFormatError("no scans found in the inputs" + (" with a camera image" if skipped else ""))
    return np.concatenate(rows).astype(np.float32), names


def write_descriptors(out: str | Path, descriptors: np.ndarray, names: list[str], config: DetectorConfig) -> None:
    """FILE.npy and FILE.npy.json (model, shape, row names), each written atomically."""
    out = Path(out)
    sidecar = {"model": config.model, "checkpoint": config.checkpoint, "rows": names, "shape": list(descriptors.shape),
               "preprocessing": config.preprocessing.digest()}
    with atomic_write(out) as f:
        np.save(f, descriptors)
    atomic_write_text(out.with_name(out.name + ".json"), json.dumps(sidecar, indent=1))
