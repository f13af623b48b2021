"""`lpr bench sim`: simulated scans per second per sensor (LiDAR alone, and with the camera image), with moving
cars and with randomised settings, building the world of the default drive, and writing rendered frames into a
bag (sqlite3, mcap)."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from lpr_core.timing import Timing, time_calls
from lpr_ros.benchmarks import BenchOptions, BenchRow

SUITE = "sim"


def run(options: BenchOptions) -> list[BenchRow]:
    from lpr_core.sim import SENSORS

    repeat = 3 if options.quick else 10
    rows = [_build_row(options)]
    cases = [(name, camera, 2, {}) for name in SENSORS for camera in (False, True)] + [("hdl64", True, 1, {})]
    cases += [("hdl64", False, 2, {"moving_cars": 12}), ("hdl64", False, 2, {"randomize": True})]
    rows += [_scan_row(options, name, camera, stride, extra, repeat) for name, camera, stride, extra in cases]
    return rows + _bag_rows(options, repeat)


def _build_row(options: BenchOptions) -> BenchRow:
    """World, route and traffic of the default drive (the 800-scan tour): what every `lpr sim` and training drive pays first."""
    from lpr_core.sim import SimConfig, simulate_drive

    seconds, triangles, scans = [], 0, 0
    for k in range(1 if options.quick else 3):
        t0 = time.perf_counter()
        drive = simulate_drive(SimConfig(seed=options.seed + k))
        seconds.append(time.perf_counter() - t0)
        triangles, scans = drive.world.n_triangles, len(drive)
    return BenchRow(SUITE, f"world + trajectory build ({scans}-scan tour)", Timing.from_seconds(seconds),
                    {"triangles": triangles})


def _scan_row(options: BenchOptions, sensor: str, camera: bool, stride: int, extra: dict, repeat: int) -> BenchRow:
    """Rendering one frame (LiDAR sweep, and the camera image when on), cycling through a short drive."""
    from lpr_core.sim import SimConfig, simulate_drive

    drive = simulate_drive(SimConfig(seed=options.seed, scans=repeat + 2, sensor=sensor, camera=camera,
                                     camera_render_stride=stride, **extra))
    points: list[int] = []

    def render_next() -> None:
        points.append(len(drive.frame(len(points) % len(drive)).scan))

    timing = time_calls(render_next, repeat=repeat, warmup=1)
    label = (f" + camera 1242x375{' (a ray per pixel)' if stride == 1 else ''}") if camera else ""
    label += "".join(f", {k.replace('_', ' ')}" + ("" if v is True else f" {v}") for k, v in extra.items())
    return BenchRow(SUITE, f"scan {sensor}{label}", timing,
                    {"scans_per_s": 1e3 / timing.mean_ms, "points": int(sum(points) / len(points))})


def _bag_rows(options: BenchOptions, scans: int) -> list[BenchRow]:
    """Serialising and writing already rendered HDL-64 + camera frames: the bag's share of `lpr sim`."""
    from lpr_core.sim import SimConfig, simulate_drive
    from lpr_ros.bags import write_drive_bag

    drive = simulate_drive(SimConfig(seed=options.seed, scans=scans))
    frames = list(drive)
    rows = []
    for storage in ("sqlite3", "mcap"):
        tmp = Path(tempfile.mkdtemp(prefix="lpr_bench_sim_"))
        try:
            t0 = time.perf_counter()
            stats = write_drive_bag(drive, tmp / "bag", storage=storage, frames=frames)
            elapsed = time.perf_counter() - t0
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        per_scan = Timing.from_seconds([elapsed / stats.scans] * stats.scans)  # one timed write: the mean per scan
        rows.append(BenchRow(SUITE, f"bag write {storage} (hdl64 + camera frames)", per_scan,
                             {"scans_per_s": stats.scans / elapsed, "MB_per_s": stats.size_bytes / 1e6 / elapsed,
                              "MB_per_scan": stats.size_bytes / 1e6 / stats.scans}))
    return rows
