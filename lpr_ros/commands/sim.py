"""`lpr sim OUT_DIR`: simulate a drive and write OUT_DIR/bag (a ROS 2 bag), OUT_DIR/poses.tum (ground truth) and
OUT_DIR/params.yaml (a ROS 2 params file with the simulated camera's extrinsic, for the node and `lpr replay`).
`lpr sim --report [OUT_DIR]`: the simulator's realism statistics next to the real scans', as a table and a picture."""

from __future__ import annotations

import argparse
import time
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import TYPE_CHECKING

from lpr_core.errors import ConfigError

if TYPE_CHECKING:
    from lpr_core.sim import Drive, SimConfig
    from lpr_ros.bags import BagWriteStats

HELP = "simulate a LiDAR (+ camera, odometry) drive with revisits into a ROS 2 bag and a TUM ground-truth file"
NODE_WINDOW_S = 30.0  # the node's default exclusion_window_s (config/*.yaml)
REPORT_DIR = Path("sim_realism")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from lpr_core.sim.config import INTENSITY_SCALES, SENSOR_NAMES, TRAJECTORY_NAMES, SimConfig
    from lpr_ros.bags import STORAGES

    defaults = SimConfig()
    parser.add_argument("out_dir", metavar="OUT_DIR", type=Path, nargs="?",
                        help=f"writes OUT_DIR/bag, OUT_DIR/poses.tum and OUT_DIR/params.yaml (with --report: "
                             f"OUT_DIR/realism.md and OUT_DIR/realism.png, default {REPORT_DIR})")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="world and route seed (default %(default)s)")
    parser.add_argument("--scans", type=int, default=defaults.scans, help="number of 10 Hz scans (default %(default)s)")
    parser.add_argument("--sensor", choices=SENSOR_NAMES, default=defaults.sensor,
                        help="beam pattern (default %(default)s)")
    parser.add_argument("--trajectory", default=defaults.trajectory, metavar="|".join(TRAJECTORY_NAMES),
                        help="route: a tour of four blocks with revisits in both directions, laps around a block, a "
                             "figure-eight, out-and-back, or a KITTI poses.txt path (default %(default)s)")
    parser.add_argument("--spacing", type=float, default=defaults.scan_spacing_m,
                        help="mean metres driven between scans (default %(default)s: 10 m/s)")
    parser.add_argument("--start-stamp", metavar="SECONDS", default=None,
                        help=f"stamp of the first scan in seconds (default {defaults.start_stamp_ns / 1e9:.0f}); a later "
                             "start is a second session of the same streets, with its own noise and traffic")
    parser.add_argument("--moving-cars", type=int, default=defaults.moving_cars, metavar="N",
                        help="other cars driving the streets near the route (default %(default)s)")
    parser.add_argument("--intensity-scale", type=float, choices=INTENSITY_SCALES, default=defaults.intensity_max,
                        help="full scale of the published intensity: 1 (KITTI), 255 (Velodyne), 65535 (Ouster) "
                             "(default %(default)g)")
    parser.add_argument("--randomize", action="store_true",
                        help="draw the sensor mount, noise, intensity scale and world density per seed (training data)")
    parser.add_argument("--storage", choices=STORAGES, default=STORAGES[0], help="bag storage (default %(default)s)")
    parser.add_argument("--no-camera", action="store_true", help="no /image and /camera_info")
    parser.add_argument("--report", action="store_true",
                        help="instead of a bag: realism statistics of simulated scans next to the real scans in "
                             "../shared/data/real, printed as a Markdown table and drawn side by side")
    parser.add_argument("--report-scans", type=int, default=10, metavar="N",
                        help="simulated scans the report measures, spread over the drive (default %(default)s)")


def parse_stamp(text: str) -> int:
    """Seconds (a decimal string) -> integer nanoseconds, exactly."""
    try:
        value = Decimal(text)
    except InvalidOperation as exc:
        raise ConfigError(f"--start-stamp must be a number of seconds, got {text!r}") from exc
    if not value.is_finite() or value < 0:
        raise ConfigError(f"--start-stamp must be a non-negative number of seconds, got {text!r}")
    return int(value * 1_000_000_000)


def run(args: argparse.Namespace) -> int:
    from lpr_core.sim import SimConfig

    extra = {} if args.start_stamp is None else {"start_stamp_ns": parse_stamp(args.start_stamp)}
    config = SimConfig(seed=args.seed, scans=args.scans, sensor=args.sensor, trajectory=args.trajectory,
                       camera=not args.no_camera and not args.report, scan_spacing_m=args.spacing,
                       moving_cars=args.moving_cars, intensity_max=args.intensity_scale, randomize=args.randomize,
                       **extra)
    if args.report:
        report(config, args.out_dir or REPORT_DIR, args.report_scans)
        return 0
    if args.out_dir is None:
        raise ConfigError("OUT_DIR is required (it receives the bag, poses.tum and params.yaml)")
    simulate(config, args.out_dir, args.storage)
    return 0


def report(config: SimConfig, out_dir: Path, n_scans: int) -> None:
    """Print the realism table of n_scans frames of the configured drive next to the real scans; write it and the picture."""
    from lpr_core.sim.report import realism_report, simulated_set
    from lpr_ros.benchmarks import real_data_dir

    if n_scans < 1:
        raise ConfigError(f"--report-scans must be at least 1, got {n_scans}")
    t0 = time.perf_counter()
    sim = simulated_set(config, n_scans)
    result = realism_report([sim], real_data_dir(), out_dir)
    print(result.table)
    print("\n" + "\n".join(f"- {note}" for note in result.notes))
    print(f"\nwrote {result.markdown_path} and {result.png_path} in {time.perf_counter() - t0:.1f} s", flush=True)


def simulate(config: SimConfig, out_dir: Path, storage: str = "sqlite3") -> Drive:
    """Simulate `config` into out_dir/bag, out_dir/poses.tum and out_dir/params.yaml, printing the summary paragraph."""
    from lpr_core.geometry import write_tum
    from lpr_core.sim import simulate_drive
    from lpr_ros.bags import write_drive_bag

    t0 = time.perf_counter()
    drive = simulate_drive(config)
    stats = write_drive_bag(drive, out_dir / "bag", storage=storage, progress=True)
    write_tum(out_dir / "poses.tum", drive.stamps_ns, drive.gt_poses)
    window = suggested_window(drive)
    write_params(out_dir / "params.yaml", drive, window)
    print(summary(drive, stats, storage, out_dir, window, time.perf_counter() - t0), flush=True)
    return drive


def suggested_window(drive: Drive) -> float | None:
    """None when the node's default 30 s exclusion window leaves the drive's revisits to find; else the simulator's
    10 s window (a short drive whose revisits come sooner)."""
    from lpr_core.evaluation import LoopProtocol
    from lpr_core.sim import SIM_PROTOCOL

    if drive.revisits(LoopProtocol(exclusion_window_s=NODE_WINDOW_S)).any():
        return None
    return SIM_PROTOCOL.exclusion_window_s


def write_params(path: Path, drive: Drive, window_s: float | None) -> None:
    """A ROS 2 params file for the bag: the camera's extrinsic (when it has a camera) and, for a short drive, the
    exclusion window; written atomically."""
    from lpr_core.files import atomic_write_text

    lines = [f"# Written by `lpr sim` for {path.parent / 'bag'} (seed {drive.config.seed}, {drive.config.sensor}, "
             f"{drive.config.trajectory}).",
             f"# loop_closure_node --ros-args --params-file {path}   or   lpr replay BAG --params {path}",
             "/**:", "  ros__parameters:"]
    body = []
    if drive.camera is not None:
        numbers = ", ".join(repr(float(v)) for v in drive.camera.extrinsic_xyzrpy())  # all floats: rcl wants one type
        body.append("    # the camera's optical frame (z forward, x right, y down) in the LiDAR frame: x y z (m) roll pitch "
                    "yaw (rad), as static_transform_publisher --x --y --z --roll --pitch --yaw")
        body.append(f"    camera_extrinsic: [{numbers}]")
    if window_s is not None:
        body.append("    # the drive's revisits come sooner than the default 30 s window allows")
        body.append(f"    exclusion_window_s: {window_s:.1f}")
    if not body:
        lines[-1] += " {}"
    atomic_write_text(path, "\n".join(lines + body) + "\n")


def summary(drive: Drive, stats: BagWriteStats, storage: str, out_dir: Path, window_s: float | None, wall_s: float) -> str:
    """One paragraph: what was driven, where the ground-truth revisits are, how far odometry drifted, what was written."""
    import numpy as np

    from lpr_core.evaluation import LoopProtocol, revisit_segments

    c = drive.config
    protocol = LoopProtocol(exclusion_window_s=NODE_WINDOW_S if window_s is None else window_s)
    mask = drive.revisits(protocol)
    segments = revisit_segments(mask)
    shown = ", ".join(f"{a}-{b}" for a, b in segments[:6]) + (", ..." if len(segments) > 6 else "")
    drift = float(np.linalg.norm(drive.odom_poses[:, :3, 3] - drive.gt_poses[:, :3, 3], axis=1).max())
    window = ("the node's default 30 s window suits it" if window_s is None else
              f"params.yaml sets exclusion_window_s: {window_s:g} (the node's default 30 s window suits longer drives)")
    return (
        f"lpr sim: {len(drive)} {c.sensor} scans{' with camera images' if c.camera else ''} along the {c.trajectory} route "
        f"(seed {c.seed}), {drive.path_length_m:.0f} m driven in {drive.duration_s:.1f} s from stamp "
        f"{drive.stamps_ns[0] / 1e9:.1f}. Ground truth: {int(mask.sum())} revisit frames in {len(segments)} segment(s) "
        f"[{shown}] (within {protocol.tp_radius_m:g} m of a scan more than {protocol.exclusion_window_s:g} s older). "
        f"Odometry strays up to {drift:.1f} m from ground truth ({100 * drift / max(drive.path_length_m, 1e-9):.1f} % of "
        f"distance). Wrote {stats.path} ({storage}, {stats.messages} messages, {stats.size_bytes / 1e6:.0f} MB), "
        f"{out_dir / 'poses.tum'} and {out_dir / 'params.yaml'}, in {wall_s:.1f} s ({len(drive) / wall_s:.2f} scans/s). "
        f"Replay it with `lpr replay {stats.path} --params {out_dir / 'params.yaml'}`: {window}."
    )
