"""`lpr bench verify`: geometric verification cost per candidate on real KITTI scan pairs, and keyframe cloud size.

Right candidates: scans 1-12 m apart in KITTI odometry 00/02/05/06/08 (the few frames in ../shared); wrong ones:
scans 58-110 m apart in 00 and first scans of different sequences. The yaw hint is Scan Context's, as the detector
gives it. Clouds are downsampled once (the stored keyframe clouds); each pair is verified `repeat` times. `accepted`
is the share accepted, `right` the share within 0.2 m of the ground-truth distance (KITTI's poses are in the camera
frame: distances compare, axes do not). Rows are skipped (n = 0) without the real data. open3d uses OpenMP: the
`threads` column is OMP_NUM_THREADS (unset: every core); cpu_p50_ms / cpu_p90_ms are the process's CPU time per
call, which a shared machine's load does not inflate the way it does wall time.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from lpr_core.models.scan_context import ScanContext, ScanContextParams
from lpr_core.preprocess import PreprocessConfig
from lpr_core.timing import Timing
from lpr_core.verify import VerificationConfig, downsample_cloud, verify_candidate
from lpr_ros.benchmarks import BenchOptions, BenchRow, real_data_dir

SUITE = "verify"
SEQUENCES = ("00", "02", "05", "06", "08")
RIGHT = [("00", q, m) for q, m in ((2, 0), (4, 0), (8, 0), (6, 2), (8, 4), (95, 94), (199, 198))] + [
    (seq, q, m) for seq in SEQUENCES[1:] for q, m in ((2, 0), (4, 0), (8, 4))]
WRONG = [("00", q, m) for q, m in ((94, 0), (198, 0), (198, 94), (199, 95), (95, 8))]
WRONG_ACROSS = [((SEQUENCES[i], 0), (SEQUENCES[j], 4)) for i in range(len(SEQUENCES)) for j in range(i)]


def _readers():
    """The KITTI readers, from their current home or the older one."""
    try:
        from lpr_core.io.readers import read_kitti_bin, read_kitti_poses
    except ImportError:
        from msg_adapters.readers import read_kitti_bin, read_kitti_poses
    return read_kitti_bin, read_kitti_poses


class _Kitti:
    """Downsampled KITTI scans and ground-truth distances, loaded on demand."""

    def __init__(self, root: Path, config: VerificationConfig) -> None:
        self.root, self.config = root, config
        self.read_bin, self.read_poses = _readers()
        self.clouds: dict[tuple[str, int], np.ndarray] = {}
        self.raw_points: list[int] = []
        self.poses = {seq: self.read_poses(root / seq / "poses.txt") for seq in SEQUENCES}

    def cloud(self, seq: str, frame: int) -> np.ndarray:
        key = (seq, frame)
        if key not in self.clouds:
            points = self.read_bin(self.root / seq / "velodyne" / f"{frame:06d}.bin").points
            self.raw_points.append(len(points))
            self.clouds[key] = downsample_cloud(points, self.config.voxel_size_m)
        return self.clouds[key]

    def distance(self, a: tuple[str, int], b: tuple[str, int]) -> float:
        if a[0] != b[0]:
            return float("inf")
        return float(np.linalg.norm(self.poses[a[0]][a[1]][:3, 3] - self.poses[b[0]][b[1]][:3, 3]))


def _scan_context_yaw(model: ScanContext, query: np.ndarray, match: np.ndarray) -> float:
    """Scan Context's yaw for a pair (query heading minus match heading), as the detector passes it on."""
    _, yaw = model.distance(model.describe_points(query), model.describe_points(match)[None])
    return float(yaw[0])


def _skipped(reason: str) -> list[BenchRow]:
    return [BenchRow(SUITE, case, Timing.from_seconds([]), {"skipped": reason})
            for case in ("kitti right pairs, SC yaw hint", "kitti right pairs, no hint", "kitti wrong pairs, SC yaw hint",
                         "kitti wrong pairs, no hint", "kitti wrong pairs, hint + global fallback", "downsample KITTI scan")]


def run(options: BenchOptions) -> list[BenchRow]:
    real = real_data_dir()
    root = real / "kitti_odometry" / "sequences" if real else None
    if root is None or not all((root / seq / "poses.txt").is_file() for seq in SEQUENCES):
        return _skipped("no real KITTI odometry scans (../shared/data/real)")
    config = VerificationConfig(seed=options.seed)
    kitti = _Kitti(root, config)
    model = ScanContext(ScanContextParams(), PreprocessConfig())
    repeat = 1 if options.quick else 3
    threads = os.environ.get("OMP_NUM_THREADS", "all")
    right = [((seq, q), (seq, m)) for seq, q, m in RIGHT]
    wrong = [((seq, q), (seq, m)) for seq, q, m in WRONG] + WRONG_ACROSS
    cases = [
        ("kitti right pairs, SC yaw hint", right, True, config),
        ("kitti right pairs, no hint", right, False, config),
        ("kitti wrong pairs, SC yaw hint", wrong, True, config),
        ("kitti wrong pairs, no hint", wrong, False, config),
        ("kitti wrong pairs, hint + global fallback", wrong, True, VerificationConfig(seed=options.seed, global_fallback=True)),
    ]
    rows = []
    for case, pairs, hinted, case_config in cases:
        seconds, cpu, accepted, right_pose = [], [], 0, 0
        for a, b in pairs:
            query, match = kitti.cloud(*a), kitti.cloud(*b)
            hint = _scan_context_yaw(model, query, match) if hinted else None
            for _ in range(repeat):
                cpu_start = time.process_time()
                result = verify_candidate(query, match, case_config, yaw_hint=hint)
                cpu.append(time.process_time() - cpu_start)
                seconds.append(result.seconds)
            accepted += result.accepted
            moved = float(np.linalg.norm(result.T_match_query[:3, 3]))
            right_pose += result.accepted and abs(moved - kitti.distance(a, b)) < 0.2
        rows.append(BenchRow(SUITE, case, Timing.from_seconds(seconds),
                             {"pairs": len(pairs), "accepted": accepted / len(pairs), "right": right_pose / len(pairs),
                              "cpu_p50_ms": float(np.percentile(cpu, 50) * 1e3),
                              "cpu_p90_ms": float(np.percentile(cpu, 90) * 1e3), "threads": threads}))
    raw = kitti.read_bin(root / "00" / "velodyne" / "000000.bin").points
    down_s = []
    for _ in range(5 * repeat):
        t0 = time.perf_counter()
        downsample_cloud(raw, config.voxel_size_m)
        down_s.append(time.perf_counter() - t0)
    points = np.array([len(c) for c in kitti.clouds.values()])
    rows.append(BenchRow(SUITE, "downsample KITTI scan", Timing.from_seconds(down_s),
                         {"raw_points": len(raw), "voxel_m": config.voxel_size_m, "points_mean": float(points.mean()),
                          "kB_float16": float(points.mean() * 3 * 2 / 1e3), "threads": threads}))
    return rows
