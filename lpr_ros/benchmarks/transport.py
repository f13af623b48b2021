"""`lpr bench transport`: does a LiDAR driver's best-effort 10 Hz stream of 2.5 MB clouds reach the node whole?

A driver-like publisher process (sensor-data QoS: best effort, keep last 5) publishes simulated HDL-64 scans
(the 300-scan loop drive, ~117k points, 2.6 MB each in the velodyne layout) at 10 Hz to loop_closure_node, which
subscribes with its default sensor-data QoS. Run twice: with Fast DDS's default transports, and with
config/fastdds_large_data.xml loaded into both processes (FASTRTPS_DEFAULT_PROFILES_FILE). Each row reports the
scans the node received (lost = published - received), dropped from its queue and processed, and whether its loop
closures equal those of the same detector run offline over the same scans in the same order (what `lpr replay`
does); both use a 10 s exclusion window (the drive lasts 30 s).

    python -m lpr_ros.benchmarks.transport [--scans 300] [--rate 10]          # both variants, a table
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lpr_core.scan import Scan
from lpr_core.timing import Timing
from lpr_ros.benchmarks import BenchOptions, BenchRow

SUITE = "transport"
SECOND = 1_000_000_000
PARAMS = {"exclusion_window_s": 10.0}  # the 30 s drive revisits its start after ~17 s
# A queue that absorbs the worker's slow moments on a shared CPU, so a dropped scan is a transport loss, not a busy
# worker (the default queue_size 5 keeps latency bounded instead; `dropped` counts what it would have dropped).
NODE_ARGS = {"queue_size": 100, "diagnostics.window_s": 600.0}
CACHE = Path(tempfile.gettempdir()) / "lpr-bench-transport"


@dataclass
class TransportResult:
    profile: str
    published: int
    received: int
    dropped: int
    processed: int
    live_loops: int
    replay_loops: int
    equal: bool
    publish_s: float
    processing_p50_ms: float
    processing_max_ms: float

    @property
    def lost(self) -> int:
        return self.published - self.received


def drive_scans(scans: int) -> Path:
    """The simulated loop drive's scans in an .npz (made once per size, cached in the temp directory)."""
    path = CACHE / f"loop-{scans}.npz"
    if path.is_file():
        return path
    from lpr_core.sim import SimConfig, simulate_drive

    CACHE.mkdir(parents=True, exist_ok=True)
    drive = simulate_drive(SimConfig(scans=scans, trajectory="loop", camera=False))
    frames = [drive.frame(i).scan for i in range(scans)]
    arrays = {"sizes": np.array([len(s) for s in frames]), "stamps": np.array([s.stamp_ns for s in frames]),
              "points": np.concatenate([s.points for s in frames]),
              "intensity": np.concatenate([s.intensity for s in frames]),
              "ring": np.concatenate([s.ring for s in frames]), "time": np.concatenate([s.time for s in frames])}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.rename(path)
    return path


def load_scans(path: Path) -> list[Scan]:
    with np.load(path) as npz:
        data = {name: npz[name] for name in npz.files}  # each npz[name] reads the whole array again
    bounds = np.concatenate([[0], np.cumsum(data["sizes"])])
    return [Scan(data["points"][a:b], stamp_ns=int(t), frame_id="velodyne", intensity=data["intensity"][a:b],
                 ring=data["ring"][a:b], time=data["time"][a:b]) for a, b, t in zip(bounds[:-1], bounds[1:], data["stamps"],
                                                                                    strict=True)]


def publish(path: Path, rate_hz: float, timeout_s: float = 60.0) -> None:
    """The driver: publish every scan once, best effort (sensor-data QoS), at rate_hz; prints a JSON line."""
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    from lpr_ros.messages import rclpy_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    scans = load_scans(path)
    rclpy.init()
    node = rclpy.create_node("lpr_bench_driver")
    pub = node.create_publisher(PointCloud2, "points", qos_profile_sensor_data)
    kit = rclpy_kit()
    deadline = time.monotonic() + timeout_s
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # discovery of the node's other endpoints settles
    t0 = time.monotonic()
    for i, scan in enumerate(scans):
        pub.publish(scan_to_pointcloud2(scan, kit))
        time.sleep(max(0.0, t0 + (i + 1) / rate_hz - time.monotonic()))
    print(json.dumps({"published": len(scans), "seconds": time.monotonic() - t0}), flush=True)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.try_shutdown()


def replay_loops(scans: list[Scan]) -> list[tuple[int, int, int, int]]:
    """The detector offline over the same scans, decoded from the same messages: (query, match) stamps and ids."""
    from lpr_core.config import load_detector_config
    from lpr_core.detector import LoopClosureDetector
    from msg_adapters.kit import rosbags_kit
    from msg_adapters.pointcloud2 import pointcloud2_to_scan, scan_to_pointcloud2

    detector = LoopClosureDetector(load_detector_config(overrides=PARAMS))
    kit = rosbags_kit()
    loops = []
    for scan in scans:
        result = detector.process(pointcloud2_to_scan(scan_to_pointcloud2(scan, kit)))
        loops += [(c.query_stamp_ns, c.match_stamp_ns, c.query_id, c.match_id) for c in result.loops]
    return loops


def same_loops(live: list[tuple[int, int, int, int]], replay: list[tuple[int, int, int, int]]) -> bool:
    """The same loops: equal keyframe ids, stamps equal to a microsecond (they travel as float seconds)."""
    live, replay = sorted(live, key=lambda r: r[2:]), sorted(replay, key=lambda r: r[2:])
    return len(live) == len(replay) and all(a[2:] == b[2:] and abs(a[0] - b[0]) < 1000 and abs(a[1] - b[1]) < 1000
                                            for a, b in zip(live, replay, strict=True))


def run_variant(path: Path, profile: str, rate_hz: float, replay: list[tuple[int, int, int, int]],
                log_dir: Path) -> TransportResult:
    """One run: node and driver processes with (profile='large_data') or without ('default') the profile."""
    from lpr_ros.live import PROFILE_ENV, NodeProcess, RosClient, large_data_profile

    saved = {k: os.environ.get(k) for k in (PROFILE_ENV, "LPR_DDS_PROFILE")}
    if profile == "default":
        os.environ["LPR_DDS_PROFILE"] = "default"
        os.environ.pop(PROFILE_ENV, None)
    else:
        os.environ.pop("LPR_DDS_PROFILE", None)
        os.environ[PROFILE_ENV] = str(large_data_profile())
    ros_args = [a for k, v in {**PARAMS, **NODE_ARGS}.items() for a in ("-p", f"{k}:={v}")]
    node = NodeProcess(ros_args, log_dir / f"node-{profile}.log")
    client = RosClient(node_name=f"lpr_bench_transport_{profile}")  # the loop subscriber (reliable, small messages)
    try:
        if not node.wait_for_output("listening on", timeout=120):
            raise RuntimeError(f"the node did not start: {node.output()}")
        from lpr_ros.live import transport_env

        driver = subprocess.run([sys.executable, "-m", "lpr_ros.benchmarks.transport", "publish", str(path),
                                 "--rate", str(rate_hz)], env=transport_env(), capture_output=True, text=True, timeout=600)
        if driver.returncode != 0:
            raise RuntimeError(f"the driver failed: {driver.stderr[-2000:]}")
        report = json.loads(driver.stdout.strip().splitlines()[-1])

        def settled(d: dict[str, str]) -> bool:
            done = int(d["scans_processed"]) + int(d["scans_dropped_queue_full"]) + int(d["scans_malformed"])
            return d["queue_length"] == "0" and done >= int(d["scans_received"])

        diag = client.wait_until(settled, timeout=300)
        time.sleep(1.0)  # the last loop messages
        live = sorted((e.query_stamp_ns, e.match_stamp_ns, e.query_id, e.match_id) for e in client.loop_edges())
    finally:
        client.close()
        node.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return TransportResult(profile, report["published"], int(diag["scans_received"]), int(diag["scans_dropped_queue_full"]),
                           int(diag["scans_processed"]), len(live), len(replay), same_loops(live, replay), report["seconds"],
                           float(diag["processing_p50_ms"]), float(diag["processing_max_ms"]))


def measure(scans: int = 300, rate_hz: float = 10.0, profiles: tuple[str, ...] = ("default", "large_data"),
            log_dir: Path | None = None) -> list[TransportResult]:
    """Both variants (rclpy in child processes only: this process's participant loads whatever each run needs)."""
    path = drive_scans(scans)
    replay = replay_loops(load_scans(path))
    log_dir = log_dir or Path(tempfile.mkdtemp(prefix="lpr-bench-transport-"))
    results = []
    for profile in profiles:  # each run in its own process: Fast DDS reads its profile once per process
        out = subprocess.run([sys.executable, "-m", "lpr_ros.benchmarks.transport", "variant", str(path), profile,
                              "--rate", str(rate_hz), "--replay", json.dumps(replay), "--logs", str(log_dir)],
                             capture_output=True, text=True, timeout=1800)
        if out.returncode != 0:
            raise RuntimeError(f"transport run {profile} failed: {out.stderr[-3000:]}")
        results.append(TransportResult(**json.loads(out.stdout.strip().splitlines()[-1])))
    return results


def run(options: BenchOptions) -> list[BenchRow]:
    scans = 100 if options.quick else 300
    rows = []
    for r in measure(scans):
        extra = {"published": r.published, "received": r.received, "lost": r.lost, "dropped": r.dropped,
                 "processed": r.processed, "live_loops": r.live_loops, "replay_loops": r.replay_loops,
                 "equal": str(r.equal).lower(), "processing_p50_ms": r.processing_p50_ms,
                 "processing_max_ms": r.processing_max_ms}
        rows.append(BenchRow(SUITE, f"{scans} HDL-64 clouds, best effort 10 Hz, {r.profile}",
                             Timing.from_seconds([r.publish_s]), extra))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command")
    pub = sub.add_parser("publish", help="(internal) the driver process")
    pub.add_argument("path", type=Path)
    pub.add_argument("--rate", type=float, default=10.0)
    var = sub.add_parser("variant", help="(internal) one run, node and driver with or without the profile")
    var.add_argument("path", type=Path)
    var.add_argument("profile", choices=("default", "large_data"))
    var.add_argument("--rate", type=float, default=10.0)
    var.add_argument("--replay", required=True)
    var.add_argument("--logs", type=Path, required=True)
    parser.add_argument("--scans", type=int, default=300)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--profiles", nargs="+", default=["default", "large_data"], choices=("default", "large_data"))
    args = parser.parse_args(argv)
    if args.command == "publish":
        publish(args.path, args.rate)
        return 0
    if args.command == "variant":
        replay = [tuple(r) for r in json.loads(args.replay)]
        print(json.dumps(asdict(run_variant(args.path, args.profile, args.rate, replay, args.logs))))
        return 0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(f"{'profile':<12} {'published':>9} {'received':>8} {'lost':>5} {'dropped':>7} {'processed':>9} "
          f"{'live loops':>10} {'replay loops':>12}  equal  worker p50/max ms")
    ok = True
    for r in measure(args.scans, args.rate, tuple(args.profiles)):
        print(f"{r.profile:<12} {r.published:>9} {r.received:>8} {r.lost:>5} {r.dropped:>7} {r.processed:>9} "
              f"{r.live_loops:>10} {r.replay_loops:>12}  {r.equal!s:<5}  {r.processing_p50_ms:.1f}/{r.processing_max_ms:.1f}",
              flush=True)
        ok &= r.profile != "large_data" or (r.lost == 0 and r.equal)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
