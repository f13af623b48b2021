"""`lpr sim OUT_DIR`: simulate a drive and write OUT_DIR/bag (a ROS 2 bag) and OUT_DIR/poses.tum (ground truth)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lpr_core.sim import Drive, SimConfig
    from lpr_ros.bags import BagWriteStats

HELP = "simulate a LiDAR (+ camera, odometry) drive with revisits into a ROS 2 bag and a TUM ground-truth file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from lpr_core.sim.config import SENSOR_NAMES, TRAJECTORY_NAMES, SimConfig
    from lpr_ros.bags import STORAGES

    defaults = SimConfig()
    parser.add_argument("out_dir", metavar="OUT_DIR", type=Path, help="writes OUT_DIR/bag and OUT_DIR/poses.tum")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="world and noise seed (default %(default)s)")
    parser.add_argument("--scans", type=int, default=defaults.scans, help="number of 10 Hz scans (default %(default)s)")
    parser.add_argument("--sensor", choices=SENSOR_NAMES, default=defaults.sensor,
                        help="beam pattern (default %(default)s)")
    parser.add_argument("--trajectory", default=defaults.trajectory, metavar="|".join(TRAJECTORY_NAMES),
                        help="route: laps around a block, a figure-eight, out-and-back, or a KITTI poses.txt path "
                             "(default %(default)s)")
    parser.add_argument("--spacing", type=float, default=defaults.scan_spacing_m,
                        help="mean metres driven between scans (default %(default)s: 10 m/s)")
    parser.add_argument("--storage", choices=STORAGES, default=STORAGES[0], help="bag storage (default %(default)s)")
    parser.add_argument("--no-camera", action="store_true", help="no /image and /camera_info")


def run(args: argparse.Namespace) -> int:
    from lpr_core.sim import SimConfig

    config = SimConfig(seed=args.seed, scans=args.scans, sensor=args.sensor, trajectory=args.trajectory,
                       camera=not args.no_camera, scan_spacing_m=args.spacing)
    simulate(config, args.out_dir, args.storage)
    return 0


def simulate(config: SimConfig, out_dir: Path, storage: str = "sqlite3") -> Drive:
    """Simulate `config` into out_dir/bag and out_dir/poses.tum, printing the summary paragraph."""
    from lpr_core.geometry import write_tum
    from lpr_core.sim import simulate_drive
    from lpr_ros.bags import write_drive_bag

    t0 = time.perf_counter()
    drive = simulate_drive(config)
    stats = write_drive_bag(drive, out_dir / "bag", storage=storage, progress=True)
    write_tum(out_dir / "poses.tum", drive.stamps_ns, drive.gt_poses)
    print(summary(drive, stats, storage, out_dir / "poses.tum", time.perf_counter() - t0), flush=True)
    return drive


def summary(drive: Drive, stats: BagWriteStats, storage: str, tum: Path, wall_s: float) -> str:
    """One paragraph: what was driven, where the ground-truth revisits are, how far odometry drifted, what was written."""
    import numpy as np

    from lpr_core.evaluation import revisit_segments
    from lpr_core.sim import SIM_PROTOCOL

    c = drive.config
    mask = drive.revisits()
    segments = revisit_segments(mask)
    shown = ", ".join(f"{a}-{b}" for a, b in segments[:6]) + (", ..." if len(segments) > 6 else "")
    drift = float(np.linalg.norm(drive.odom_poses[:, :3, 3] - drive.gt_poses[:, :3, 3], axis=1).max())
    return (
        f"lpr sim: {len(drive)} {c.sensor} scans{' with camera images' if c.camera else ''} along the {c.trajectory} route "
        f"(seed {c.seed}), {drive.path_length_m:.0f} m driven. Ground truth: {int(mask.sum())} revisit frames in "
        f"{len(segments)} segment(s) [{shown}] (within {SIM_PROTOCOL.tp_radius_m:g} m of a scan more than "
        f"{SIM_PROTOCOL.exclusion_window_s:g} s older). Odometry strays up to {drift:.1f} m from ground truth "
        f"({100 * drift / max(drive.path_length_m, 1e-9):.1f} % of distance). Wrote {stats.path} ({storage}, "
        f"{stats.messages} messages, {stats.size_bytes / 1e6:.0f} MB) and {tum}, in {wall_s:.1f} s "
        f"({len(drive) / wall_s:.2f} scans/s). The drive lasts {len(drive) * drive.sensor.sweep_s:.0f} s: replay it with "
        f"`lpr replay {stats.path} -p exclusion_window_s={SIM_PROTOCOL.exclusion_window_s:g}` (the node's default 30 s "
        "window suits real drives)."
    )
