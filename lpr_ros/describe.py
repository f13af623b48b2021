"""Descriptors of scan files or a bag, for `lpr descriptors` (offline evaluation and training data)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from lpr_core.config import DetectorConfig
from lpr_core.errors import FileFormatError
from lpr_core.files import atomic_write, atomic_write_text
from lpr_core.io.readers import read_scan_file
from lpr_core.models import load_model
from lpr_core.scan import Scan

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


def iter_scans(paths: list[Path], topic: str | None = None) -> Iterator[tuple[str, Scan]]:
    """(row name, Scan) for every scan file, and every PointCloud2 message of any bag, in order."""
    for path in paths:
        if _is_bag(path):
            yield from _bag_scans(path, topic)
        else:
            yield str(path), read_scan_file(path)


def _bag_scans(path: Path, topic: str | None) -> Iterator[tuple[str, Scan]]:
    from lpr_ros.replay import POINTCLOUD2, open_bag, points_connection
    from msg_adapters.pointcloud2 import pointcloud2_to_scan

    with open_bag(path) as reader:
        connection = points_connection(reader.connections, topic, path)
        for _, _, raw in reader.messages(connections=[connection]):
            scan = pointcloud2_to_scan(reader.deserialize(raw, POINTCLOUD2))
            yield f"{path}:{connection.topic}@{scan.stamp_ns}", scan


def describe_inputs(inputs: list[str], config: DetectorConfig, topic: str | None = None, batch: int = 16
                    ) -> tuple[np.ndarray, list[str]]:
    """N x D float32 descriptors (flattened) of every scan of the inputs, and the row names."""
    model = load_model(config)
    names: list[str] = []
    rows: list[np.ndarray] = []
    pending = []
    for name, scan in iter_scans(expand_inputs(inputs), topic):
        names.append(name)
        pending.append(model.prepare(scan))
        if len(pending) >= batch:
            rows.append(model.describe(pending).reshape(len(pending), -1))
            pending = []
    if pending:
        rows.append(model.describe(pending).reshape(len(pending), -1))
    if not rows:
        raise FileFormatError("no scans found in the inputs")
    return np.concatenate(rows).astype(np.float32), names


def write_descriptors(out: str | Path, descriptors: np.ndarray, names: list[str], config: DetectorConfig) -> None:
    """FILE.npy and FILE.npy.json (model, shape, row names), each written atomically."""
    out = Path(out)
    sidecar = {"model": config.model, "checkpoint": config.checkpoint, "rows": names, "shape": list(descriptors.shape),
               "preprocessing": config.preprocessing.digest()}
    with atomic_write(out) as f:
        np.save(f, descriptors)
    atomic_write_text(out.with_name(out.name + ".json"), json.dumps(sidecar, indent=1))
