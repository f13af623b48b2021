"""Per-scan cost of the live path, stage by stage: PointCloud2 -> Scan, preprocessing, descriptor, database
query (+ insertion), for each built model, on a real 125k-point KITTI scan (a simulated HDL-64 scan without
../shared). The issue's target for Scan Context is 20 ms end to end on this 2-core machine."""

from __future__ import annotations

import time

import numpy as np

from lpr_core.config import load_detector_config
from lpr_core.detector import LoopClosureDetector
from lpr_core.models import UNTRAINED, available, model_class
from lpr_core.scan import Scan
from lpr_core.timing import Timing
from lpr_ros.benchmarks import BenchOptions, BenchRow, real_data_dir
from msg_adapters.kit import rosbags_kit
from msg_adapters.pointcloud2 import pointcloud2_to_scan, scan_to_pointcloud2


def benchmark_scan() -> tuple[Scan, str]:
    """The largest real KITTI scan available (about 125k points), else a simulated HDL-64 scan."""
    data = real_data_dir()
    if data is not None:
        from lpr_core.io.readers import read_kitti_bin

        files = sorted((data / "kitti_odometry" / "sequences").glob("*/velodyne/*.bin"))
        best = max(files, key=lambda p: p.stat().st_size)
        return read_kitti_bin(best), f"KITTI {best.parent.parent.name}/{best.name}"
    from lpr_core.sim import SimConfig, simulate_drive

    return simulate_drive(SimConfig(scans=1, camera=False)).frame(0).scan, "simulated HDL-64"


def run(options: BenchOptions) -> list[BenchRow]:
    scan, source = benchmark_scan()
    repeats = 10 if options.quick else 60
    database_size = 500 if options.quick else 3000
    rng = np.random.default_rng(options.seed)
    rows = []
    for model in available():
        if model_class(model).needs_camera:
            continue  # camera models are timed by `lpr bench models` with images
        weights = {"checkpoint": UNTRAINED, "distance_threshold": 1.0} if model_class(model).needs_checkpoint else {}
        config = load_detector_config(model=model, overrides={"exclusion_window_s": 0.0, **weights})
        detector = LoopClosureDetector(config)
        # a database of realistic size: the same scan seen from many headings and offsets
        for i in range(database_size):
            yaw = rng.uniform(-np.pi, np.pi)
            c, s = np.cos(yaw), np.sin(yaw)
            pts = scan.points[:: 8] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32).T
            pts = pts + rng.normal(0, 2.0, (1, 3)).astype(np.float32) * [1, 1, 0]
            detector.process(Scan(pts.astype(np.float32), stamp_ns=i * 100_000_000))
        msg = scan_to_pointcloud2(scan, rosbags_kit())
        stage: dict[str, list[float]] = {k: [] for k in ("convert", "preprocess", "describe", "query", "total")}
        for r in range(repeats):
            t0 = time.perf_counter()
            decoded = pointcloud2_to_scan(msg)
            decoded.stamp_ns = (database_size + r) * 100_000_000
            t1 = time.perf_counter()
            result = detector.process(decoded)
            t2 = time.perf_counter()
            stage["convert"].append(t1 - t0)
            for name, seconds in result.seconds.items():
                stage[name].append(seconds)
            stage["total"].append(t2 - t0)
        for name, samples in stage.items():
            rows.append(BenchRow("pipeline", f"{model} {name}", Timing.from_seconds(samples),
                                 {"points": len(scan), "db": database_size, "scan": source}))
    return rows
