"""`lpr bench conversion`: PointCloud2 <-> Scan time for a ~130k-point cloud in the layouts drivers publish.

The cloud is KITTI object frame 000000 (115k points) when the real data is present, else a synthetic cloud
of the same size; driver layouts tile it to an Ouster OS1-64 frame (64 x 2048 = 131072 points).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lpr_core.io.point_fields import DRIVER_LAYOUTS
from lpr_core.scan import Scan
from lpr_core.timing import time_calls
from lpr_ros.benchmarks import BenchOptions, BenchRow, real_data_dir
from lpr_ros.messages import rclpy_kit
from msg_adapters.kit import rosbags_kit
from msg_adapters.pointcloud2 import pointcloud2_to_scan, records_to_pointcloud2, scan_to_pointcloud2

STAMP_NS = 1_700_000_000_000_000_000
OUSTER_ROWS, OUSTER_COLUMNS = 64, 2048
SWEEP_S = 0.1


def run(options: BenchOptions) -> list[BenchRow]:
    repeat = 5 if options.quick else 30
    scan, source = _source_scan(options.seed)
    kits = {"rosbags": rosbags_kit(), "rclpy": rclpy_kit()}
    rows = []

    def add(case: str, fn: Callable[[], object], msg: object) -> None:
        extra = {"points": int(msg.width) * int(msg.height), "point_step": int(msg.point_step), "source": source}
        rows.append(BenchRow("conversion", case, time_calls(fn, repeat=repeat), extra))

    for name, kit in kits.items():
        msg = scan_to_pointcloud2(scan, kit)
        add(f"decode xyzi+ring+time 22 B ({name})", lambda msg=msg: pointcloud2_to_scan(msg), msg)
        add(f"encode xyzi+ring+time 22 B ({name})", lambda kit=kit: scan_to_pointcloud2(scan, kit), msg)
    kit = kits["rosbags"]
    ouster = _driver_records("ouster", scan).reshape(OUSTER_ROWS, OUSTER_COLUMNS)
    with_holes = ouster.copy()
    with_holes["x"][:, ::10] = np.nan  # no-return pixels, is_dense false
    clouds = {
        "decode ouster 48 B organized 64x2048": (ouster, False),
        "decode ouster 48 B organized, 10% NaN": (with_holes, False),
        "decode ouster 48 B organized, big-endian": (ouster, True),
        "decode hesai 48 B, float64 absolute time": (_driver_records("hesai", scan), False),
        "decode nebula 32 B u8/u16/f32 mix": (_driver_records("nebula", scan), False),
    }
    for case, (records, is_bigendian) in clouds.items():
        msg = records_to_pointcloud2(records, kit, STAMP_NS, "lidar", is_bigendian=is_bigendian)
        add(case, lambda msg=msg: pointcloud2_to_scan(msg), msg)
    return rows


def _source_scan(seed: int) -> tuple[Scan, str]:
    """KITTI 000000.bin with a synthetic ring and time, or a synthetic 130k-point cloud when the real data is absent."""
    real = real_data_dir()
    path = real / "kitti_object" / "velodyne" / "000000.bin" if real else None
    rng = np.random.default_rng(seed)
    if path is not None and path.is_file():
        raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
        points, intensity, source = raw[:, :3].copy(), raw[:, 3].copy(), "kitti 000000.bin"
    else:
        directions = rng.normal(size=(130_000, 3)) * [1.0, 1.0, 0.1]
        points = (directions / np.linalg.norm(directions, axis=1, keepdims=True) * rng.uniform(2, 80, (130_000, 1)))
        points, intensity, source = points.astype(np.float32), rng.random(130_000, dtype=np.float32), "synthetic"
    n = len(points)
    return Scan(points=points, stamp_ns=STAMP_NS, frame_id="velodyne", intensity=intensity,
                ring=(np.arange(n) % 64).astype(np.uint16), time=np.linspace(0, SWEEP_S, n, dtype=np.float32)), source


def _driver_records(layout: str, scan: Scan) -> np.ndarray:
    """The scan tiled to an OS1-64 frame's point count, in a driver layout (values plausible, not calibrated)."""
    n = OUSTER_ROWS * OUSTER_COLUMNS
    records = np.zeros(n, dtype=DRIVER_LAYOUTS[layout])
    points = np.resize(scan.points, (n, 3))
    for i, axis in enumerate("xyz"):
        records[axis] = points[:, i]
    names = records.dtype.names
    records["intensity"] = np.resize(scan.intensity, n) * (255 if records.dtype["intensity"].kind == "u" else 1)
    rel_time = np.tile(np.linspace(0, SWEEP_S, OUSTER_COLUMNS, endpoint=False), OUSTER_ROWS)
    ring = np.repeat(np.arange(OUSTER_ROWS), OUSTER_COLUMNS)
    for name in {"ring", "channel"} & set(names):
        records[name] = ring
    if "t" in names or "time_stamp" in names:
        records["t" if "t" in names else "time_stamp"] = rel_time * 1e9
    if "timestamp" in names:
        records["timestamp"] = STAMP_NS * 1e-9 + rel_time
    return records

