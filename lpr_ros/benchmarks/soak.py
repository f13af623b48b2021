"""`make soak`: the node under faults, as figures (measured, never asserted as times).

    python -m lpr_ros.benchmarks.soak fuzz [--messages 10000] [--live 500]
    python -m lpr_ros.benchmarks.soak overload [--minutes 5] [--factor 3]
    python -m lpr_ros.benchmarks.soak restart [--keyframes 100000]
    python -m lpr_ros.benchmarks.database soak --runs 50            # kill -9 during saves (lpr_ros.benchmarks.database)

- fuzz: generated PointCloud2 messages (hypothesis: random fields, datatypes, offsets, counts, point_step and
  row_step, endianness, truncated or oversized data, NaN/inf/huge values, huge, zero and negative sizes) through
  pointcloud2_to_scan as rosbags messages (which take any value), counting decoded ones, MessageFormatErrors and
  anything else (a crash), RuntimeWarnings; the decoder's memory (RSS before and after decoding 500 generated
  messages 20 times; the generating run's own RSS grows with hypothesis' bookkeeping); then `--live` of them
  as rclpy messages (field types enforced) through a running loop_closure_node: its counts, errors and RSS.
- overload: the node's sustainable rate is measured (1 / its worker's p50 on the 300-scan simulated loop drive at
  5 Hz), then the drive is published, looped with increasing stamps, at factor x that rate for `minutes`, with the
  default parameters and a database_path (autosaves run): the latency p99 (message arrival to results, queue wait
  included) over 60 s windows, RSS at the start and the end, database size, scans received, processed and dropped.
- restart: a database of `keyframes` Scan Context keyframes (500-point clouds) is written, then the node started on
  it: the time from start to "listening", beside the same start on an empty database, and the node's RSS.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lpr_core.errors import MessageFormatError
from lpr_core.scan import Scan
from lpr_core.timing import Timing
from lpr_ros.benchmarks import BenchOptions, BenchRow

SUITE = "soak"
SECOND = 1_000_000_000
UINT32_MAX = 2**32 - 1
FIELD_NAMES = ("x", "y", "z", "intensity", "ring", "time", "t", "i", "timestamp", "offset_time", "channel",
               "reflectivity", "line", "rgb", "_", "")
SPECIAL = (float("nan"), float("inf"), float("-inf"), 3.4e38, -3.4e38, 1e300, -0.0, 5e-324, 1.5, -20.0, 1e12)


def rss_mb(pid: int | None = None) -> float:
    """Resident memory of a process (this one by default), MB."""
    for line in Path(f"/proc/{pid or os.getpid()}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pointcloud2_messages(kit: Any, bounded: bool) -> Any:
    """A hypothesis strategy of PointCloud2 messages built with `kit`. bounded: every integer within its ROS type
    (rclpy enforces them); otherwise also negative and beyond uint32 (rosbags and duck-typed messages take any)."""
    from hypothesis import strategies as st

    small = st.integers(0, 64)
    uint32 = st.one_of(small, st.integers(0, UINT32_MAX), st.sampled_from([UINT32_MAX, 2**31, 2**31 - 1]))
    wild = uint32 if bounded else st.one_of(uint32, st.integers(-(2**33), -1), st.integers(2**32, 2**40))
    datatype = st.integers(0, 255) if bounded else st.integers(-3, 300)
    pointfield = st.builds(lambda n, o, d, c: kit.new("sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=c),
                           st.sampled_from(FIELD_NAMES), st.one_of(st.integers(0, 48), wild),
                           st.one_of(st.integers(1, 8), datatype), st.one_of(st.integers(0, 3), wild))

    @st.composite
    def message(draw: Any) -> Any:
        fields = draw(st.lists(pointfield, max_size=8))
        if draw(st.booleans()):  # a plausible x, y, z layout first, so decoding gets past the field checks
            width_of = {7: 4, 8: 8, 1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4}
            kind = draw(st.sampled_from(sorted(width_of)))
            fields = [kit.new("sensor_msgs/msg/PointField", name=a, offset=i * width_of[kind], datatype=kind, count=1)
                      for i, a in enumerate("xyz")] + fields
        height = draw(st.one_of(st.integers(0, 4), wild))
        width = draw(st.one_of(st.integers(0, 40), wild))
        point_step = draw(st.one_of(st.integers(0, 64), wild))
        row_step = draw(st.one_of(st.just(None), st.integers(0, 4096), wild))
        row_step = width * point_step if row_step is None else row_step
        declared = width * height * point_step if 0 <= width * height * point_step <= 1 << 16 else 64
        size = draw(st.one_of(st.just(declared), st.integers(0, 4096), st.just(max(declared - 1, 0)), st.just(declared + 7)))
        if draw(st.booleans()):  # floats that break casts
            values = np.array(draw(st.lists(st.sampled_from(SPECIAL), min_size=1, max_size=16)))
            with np.errstate(over="ignore"):  # 1e300 as float32 is inf: wanted
                chunk = values.astype(draw(st.sampled_from(["<f4", ">f4", "<f8", ">f8"]))).tobytes()
        else:
            chunk = draw(st.binary(min_size=1, max_size=64))
        data = (chunk * (size // len(chunk) + 1))[:size]
        sec = draw(st.integers(-(2**31), 2**31 - 1) if bounded else st.integers(-(2**40), 2**40))
        header = kit.header(sec * SECOND + draw(st.integers(0, 999_999_999)), draw(st.sampled_from(["velodyne", "", "lidar"])))
        return kit.new("sensor_msgs/msg/PointCloud2", header=header, height=height, width=width, fields=fields,
                       is_bigendian=draw(st.booleans()), point_step=point_step, row_step=row_step,
                       data=kit.uint8_array(data), is_dense=draw(st.booleans()))

    return message()


def generated_clouds(kit: Any, count: int, bounded: bool = True) -> list[Any]:
    """`count` messages of pointcloud2_messages (generation only: no shrinking, no example database)."""
    from hypothesis import HealthCheck, Phase, given, settings

    generated: list[Any] = []

    @settings(max_examples=count, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(pointcloud2_messages(kit, bounded))
    def collect(msg: Any) -> None:
        generated.append(msg)

    collect()
    return generated


def check_scan(scan: Scan) -> str | None:
    """What is wrong with a decoded Scan (None: nothing): finite float32 N x 3 points, per-point arrays alike."""
    n = len(scan.points)
    if scan.points.dtype != np.float32 or scan.points.shape != (n, 3) or not np.isfinite(scan.points).all():
        return "points are not finite float32 N x 3"
    for name in ("intensity", "ring", "time"):
        values = getattr(scan, name)
        if values is not None and values.shape != (n,):
            return f"{name} has shape {values.shape} for {n} points"
    if scan.time is not None and not np.isfinite(scan.time).all():
        return "time is not finite"
    return None


def decoder_memory(count: int = 500, repeats: int = 20) -> tuple[float, float]:
    """RSS (MB) before and after decoding `count` generated messages `repeats` times: the decoder alone (hypothesis'
    own bookkeeping grows with the examples it generates, so the generating run's RSS says little)."""
    import gc

    from msg_adapters.kit import rosbags_kit
    from msg_adapters.pointcloud2 import pointcloud2_to_scan

    batch = generated_clouds(rosbags_kit(), count, bounded=False)
    gc.collect()
    before = rss_mb()
    for _ in range(repeats):
        for msg in batch:
            with contextlib.suppress(MessageFormatError):
                pointcloud2_to_scan(msg)
    gc.collect()
    return before, rss_mb()


@dataclass
class FuzzReport:
    messages: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)  # decoded / MessageFormatError / <exception type>
    crashes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    rss_start_mb: float = 0.0
    rss_end_mb: float = 0.0


def fuzz_adapter(messages: int, bounded: bool = False, kit: Any = None) -> FuzzReport:
    """`messages` generated clouds through pointcloud2_to_scan (rosbags messages unless kit is given)."""
    from hypothesis import HealthCheck, Phase, given, settings

    from msg_adapters.kit import rosbags_kit
    from msg_adapters.pointcloud2 import pointcloud2_to_scan

    report = FuzzReport(rss_start_mb=rss_mb())

    @settings(max_examples=messages, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(pointcloud2_messages(kit or rosbags_kit(), bounded))
    def one(msg: Any) -> None:
        report.messages += 1
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                problem = check_scan(pointcloud2_to_scan(msg))
                report.outcomes["decoded" if problem is None else "bad scan"] += 1
                if problem is not None and len(report.crashes) < 10:
                    report.crashes.append(problem)
            except MessageFormatError as exc:
                report.outcomes["MessageFormatError" if str(exc) else "MessageFormatError without a message"] += 1
            except Exception as exc:
                report.outcomes[type(exc).__name__] += 1
                if len(report.crashes) < 10:
                    report.crashes.append(f"{type(exc).__name__}: {exc}")
        for w in caught:
            if len(report.warnings) < 10:
                report.warnings.append(f"{w.category.__name__}: {w.message}")
            report.outcomes["warnings"] += 1

    one()
    report.rss_end_mb = rss_mb()
    return report


def fuzz_live(count: int, log_dir: Path) -> dict[str, Any]:
    """`count` generated rclpy clouds through a running node, then one good scan: its counts and RSS."""

    from lpr_core.sim import SimConfig, simulate_drive
    from lpr_ros.live import NodeProcess, RosClient
    from lpr_ros.messages import rclpy_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    kit = rclpy_kit()
    generated = generated_clouds(kit, count)
    node = NodeProcess(["-p", "qos_overrides./points.subscription.reliability:=reliable",
                        "-p", "qos_overrides./points.subscription.depth:=1000", "-p", "queue_size:=1000",
                        "-p", "diagnostics.window_s:=3600.0", "-p", "verification:=none"], log_dir / "fuzz-node.log")
    client = RosClient(node_name="lpr_soak_fuzz")
    try:
        if not (client.wait_for_subscriber(60) and node.wait_for_output("listening on", 60)):
            raise RuntimeError(f"the node did not start: {node.output()}")
        rss_start = node.rss_mb()
        for msg in generated:
            client.points_pub.publish(msg)
            time.sleep(0.005)
        good = simulate_drive(SimConfig(scans=1, camera=False)).frame(0).scan
        client.points_pub.publish(scan_to_pointcloud2(Scan(good.points, stamp_ns=SECOND, frame_id="velodyne"), kit))
        total = len(generated) + 1
        diag = client.wait_until(lambda d: int(d["scans_processed"]) + int(d["scans_malformed"]) >= total
                                 and d["queue_length"] == "0", timeout=300)
        rss_end = node.rss_mb()
        alive = node.proc.poll() is None
    finally:
        client.close()
        code = node.stop()
    return {"published": total, "received": int(diag["scans_received"]), "malformed": int(diag["scans_malformed"]),
            "rejected": int(diag["scans_rejected"]), "processed": int(diag["scans_processed"]),
            "errors": int(diag["errors"]), "keyframes": int(diag["keyframes"]), "alive": alive, "exit_code": code,
            "tracebacks": node.output().count("Traceback"), "rss_start_mb": round(rss_start, 1),
            "rss_end_mb": round(rss_end, 1)}


def fuzz(messages: int, live: int, log_dir: Path) -> dict[str, Any]:
    adapter = fuzz_adapter(messages)
    before, after = decoder_memory()
    result: dict[str, Any] = {"adapter": {"messages": adapter.messages, **adapter.outcomes,
                                          "rss_start_mb": round(adapter.rss_start_mb, 1),
                                          "rss_end_mb": round(adapter.rss_end_mb, 1),
                                          "decoder_rss_before_mb": round(before, 1), "decoder_rss_after_mb": round(after, 1),
                                          "decoder_decodes": 500 * 20,
                                          "crashes": adapter.crashes, "warnings": adapter.warnings}}
    if live:
        result["live"] = fuzz_live(live, log_dir)
    return result


def overload(minutes: float, factor: float, log_dir: Path) -> dict[str, Any]:
    """factor x the node's sustainable rate for `minutes` (module docstring)."""
    from lpr_ros.benchmarks.transport import drive_scans, load_scans
    from lpr_ros.live import NodeProcess, RosClient
    from lpr_ros.messages import rclpy_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    scans = load_scans(drive_scans(300))
    messages = [scan_to_pointcloud2(s, rclpy_kit()) for s in scans]
    period_ns = 100_000_000
    database = log_dir / "overload.lprdb"
    shutil.rmtree(database, ignore_errors=True)
    node = NodeProcess(["-p", "qos_overrides./points.subscription.reliability:=reliable", "-p", f"database_path:={database}",
                        "-p", "diagnostics.window_s:=60.0"], log_dir / "overload-node.log")
    client = RosClient(node_name="lpr_soak_overload")
    sent = 0

    def publish(count: int, rate_hz: float) -> float:
        nonlocal sent
        t0 = time.monotonic()
        for i in range(count):
            msg = messages[sent % len(messages)]
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_700_000_000 * SECOND + sent * period_ns, SECOND)
            client.points_pub.publish(msg)
            sent += 1
            time.sleep(max(0.0, t0 + (i + 1) / rate_hz - time.monotonic()))
        return count / (time.monotonic() - t0)

    try:
        if not (client.wait_for_subscriber(60) and node.wait_for_output("listening on", 60)):
            raise RuntimeError(f"the node did not start: {node.output()}")
        publish(60, 5.0)  # calibration: the worker keeps up at 5 Hz
        calib = client.wait_until(lambda d: d["scans_processed"] == "60", timeout=120)
        sustainable = 1000.0 / float(calib["processing_p50_ms"])
        rate = factor * sustainable
        rss_start = node.rss_mb()
        before = {k: int(calib[k]) for k in ("scans_received", "scans_processed", "scans_dropped_queue_full")}
        p99, samples, published_rates = [], [], []
        deadline = time.monotonic() + minutes * 60
        while time.monotonic() < deadline:
            published_rates.append(publish(max(1, round(rate * 30)), rate))  # 30 s at a time
            diag = client.latest_diagnostics()
            p99.append(float(diag["latency_p99_ms"]))
            samples.append({"t_s": round(minutes * 60 - (deadline - time.monotonic()), 1), "rss_mb": round(node.rss_mb(), 1),
                            "latency_p99_ms": float(diag["latency_p99_ms"]), "database_size": int(diag["database_size"])})
        final = client.wait_until(lambda d: d["queue_length"] == "0", timeout=120)
        rss_end = node.rss_mb()
    finally:
        client.close()
        code = node.stop()
    delta = {k: int(final[k]) - before[k] for k in before}
    return {"sustainable_hz": round(sustainable, 1), "target_hz": round(rate, 1),
            "published_hz": round(float(np.mean(published_rates)), 1), "minutes": minutes,
            "published": sent - 60, "received": delta["scans_received"], "processed": delta["scans_processed"],
            "dropped": delta["scans_dropped_queue_full"], "latency_p99_ms_max": max(p99), "latency_p99_ms_last": p99[-1],
            "rss_start_mb": round(rss_start, 1), "rss_end_mb": round(rss_end, 1),
            "database_size": int(final["database_size"]), "errors": int(final["errors"]), "exit_code": code,
            "disk_mb": round(sum(p.stat().st_size for p in database.rglob("*") if p.is_file()) / 2**20, 1),
            "samples": samples}


def build_database(path: Path, keyframes: int, seed: int = 0) -> float:
    """A Scan Context database of `keyframes` keyframes (descriptors near real ones, 500-point clouds); seconds."""
    from lpr_core.config import load_detector_config
    from lpr_core.database import KeyframeDatabase
    from lpr_core.detector import LoopClosureDetector
    from lpr_ros.benchmarks.transport import drive_scans, load_scans

    detector = LoopClosureDetector(load_detector_config())
    scans = load_scans(drive_scans(300))[:: 30]
    prepared = [detector.model.prepare(s) for s in scans]
    descriptors = [detector.model.describe([p])[0] for p in prepared]
    rng = np.random.default_rng(seed)
    db = KeyframeDatabase(detector.schema(), index=detector.config.database_index)
    t0 = time.perf_counter()
    for i in range(keyframes):
        descriptor = (descriptors[i % len(descriptors)] + rng.normal(0, 0.05, descriptors[0].shape)).astype(np.float32)
        key = detector.model.key(descriptor[None])[0]
        cloud = rng.uniform(-40, 40, (500, 3)).astype(np.float32)
        pose = np.eye(4)
        pose[:3, 3] = (i * 1.0, 0.0, 0.0)
        db.add(descriptor, 1_600_000_000 * SECOND + i * 100_000_000, i, pose=pose, key=key, cloud=cloud)
    db.save(path)
    return time.perf_counter() - t0


def restart(keyframes: int, log_dir: Path) -> dict[str, Any]:
    """Node start to "listening" on an empty database and on one of `keyframes` keyframes."""
    from lpr_core.config import load_detector_config
    from lpr_core.database import open_database
    from lpr_core.detector import LoopClosureDetector
    from lpr_ros.live import NodeProcess

    database = log_dir / f"restart-{keyframes}.lprdb"
    shutil.rmtree(database, ignore_errors=True)
    build_s = build_database(database, keyframes)
    schema = LoopClosureDetector(load_detector_config()).schema()
    t0 = time.perf_counter()
    open_database(database, schema)
    open_s = time.perf_counter() - t0

    def start(path: Path | None, name: str) -> tuple[float, float, str]:
        args = ["-p", f"database_path:={path}"] if path is not None else []
        t0 = time.monotonic()
        node = NodeProcess(args, log_dir / f"restart-{name}.log")
        listening = node.wait_for_output("listening on", timeout=600)
        seconds = time.monotonic() - t0
        rss = node.rss_mb()
        line = next((ln for ln in node.output().splitlines() if "listening on" in ln), node.output()[-300:])
        node.stop()
        if not listening:
            raise RuntimeError(f"the node did not start: {node.output()[-2000:]}")
        return seconds, rss, line

    empty_s, empty_rss, _ = start(None, "empty")
    loaded_s, loaded_rss, line = start(database, "loaded")
    disk_mb = sum(p.stat().st_size for p in database.rglob("*") if p.is_file()) / 2**20
    shutil.rmtree(database, ignore_errors=True)
    return {"keyframes": keyframes, "disk_mb": round(disk_mb, 1), "build_and_save_s": round(build_s, 1),
            "open_database_s": round(open_s, 2), "node_start_empty_s": round(empty_s, 2),
            "node_start_loaded_s": round(loaded_s, 2), "load_s": round(loaded_s - empty_s, 2),
            "node_rss_empty_mb": round(empty_rss, 1), "node_rss_loaded_mb": round(loaded_rss, 1), "log": line}


def run(options: BenchOptions) -> list[BenchRow]:
    """`lpr bench soak`: the quick versions (fuzz 2,000 + 100 live, restart on 10,000 keyframes)."""
    with tempfile.TemporaryDirectory(prefix="lpr-soak-") as tmp:
        log_dir = Path(tmp)
        f = fuzz(2000 if options.quick else 10_000, 100 if options.quick else 500, log_dir)
        r = restart(10_000 if options.quick else 100_000, log_dir)
    a = f["adapter"]
    rows = [BenchRow(SUITE, f"fuzz pointcloud2_to_scan x{a['messages']}", Timing.from_seconds([]),
                     {k: v for k, v in a.items() if not isinstance(v, list)}),
            BenchRow(SUITE, f"fuzz live node x{f['live']['published']}", Timing.from_seconds([]), f["live"]),
            BenchRow(SUITE, f"restart with {r['keyframes']} keyframes", Timing.from_seconds([r["load_s"]]),
                     {k: v for k, v in r.items() if k != "log"})]
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=("fuzz", "overload", "restart", "all"))
    parser.add_argument("--messages", type=int, default=10_000)
    parser.add_argument("--live", type=int, default=500)
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--factor", type=float, default=3.0)
    parser.add_argument("--keyframes", type=int, default=100_000)
    parser.add_argument("--logs", type=Path, default=None, help="keep the node logs here (default: a temporary folder)")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    log_dir = args.logs or Path(tempfile.mkdtemp(prefix="lpr-soak-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    if args.what in ("fuzz", "all"):
        results["fuzz"] = fuzz(args.messages, args.live, log_dir)
        print(json.dumps({"fuzz": results["fuzz"]}), flush=True)
    if args.what in ("overload", "all"):
        results["overload"] = overload(args.minutes, args.factor, log_dir)
        print(json.dumps({"overload": results["overload"]}), flush=True)
    if args.what in ("restart", "all"):
        results["restart"] = restart(args.keyframes, log_dir)
        print(json.dumps({"restart": results["restart"]}), flush=True)
    print(f"node logs in {log_dir}", file=sys.stderr)
    fuzzed = results.get("fuzz", {})
    crashed = fuzzed.get("adapter", {}).get("crashes") or fuzzed.get("live", {}).get("errors")
    return 1 if crashed else 0


if __name__ == "__main__":
    sys.exit(main())
