"""loop_closure_node as users run it: a real process on real DDS (localhost), fed real KITTI scans."""

from __future__ import annotations

import functools
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from lpr_core.io.readers import read_kitti_bin
from lpr_core.scan import Scan
from lpr_ros.live import NodeProcess, RosClient, run_node_to_exit

REPO = Path(__file__).resolve().parents[1]
SECOND = 1_000_000_000
RELIABLE = "qos_overrides./points.subscription.reliability:=reliable"  # no DDS loss between test and node


@pytest.fixture(params=["kitti", "sim"])
def kitti_scans(request) -> list[Scan]:
    """Nine consecutive scans about a metre apart: KITTI 00 frames 0-8 where ../shared has them, and simulated
    HDL-64 scans always (a user's clone runs every node test)."""
    if request.param == "kitti":
        real_data = request.getfixturevalue("real_data")
        files = sorted((real_data / "kitti_odometry/sequences/00/velodyne").glob("00000[0-8].bin"))
        return [read_kitti_bin(f) for f in files]
    return sim_scans()


@functools.cache
def sim_scans() -> list[Scan]:
    from lpr_core.sim import SimConfig, simulate_drive

    drive = simulate_drive(SimConfig(seed=2, scans=9, camera=False))
    return [drive.frame(i).scan for i in range(9)]


@pytest.fixture
def node_factory(ros_domain, tmp_path):
    started: list[NodeProcess] = []

    def start(*ros_args: str, log: str = "node.log") -> NodeProcess:
        node = NodeProcess(list(ros_args), tmp_path / log)
        started.append(node)
        return node

    yield start
    for node in started:
        node.stop(signal.SIGKILL if node.proc.poll() is None else signal.SIGINT)


@pytest.fixture
def client(ros_domain):
    c = RosClient()
    yield c
    c.close()


def cloud(scan: Scan, stamp_ns: int):
    from lpr_ros.messages import rclpy_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    return scan_to_pointcloud2(Scan(scan.points, stamp_ns=stamp_ns, frame_id="velodyne", intensity=scan.intensity), rclpy_kit())


def publish_laps(client: RosClient, scans: list[Scan], laps: int, start_ns: int, gap_s: float = 40.0,
                 period_s: float = 0.1) -> int:
    """Drive the same frames `laps` times, gap_s apart in message time; returns how many were published."""
    count = 0
    for lap in range(laps):
        for i, scan in enumerate(scans):
            client.points_pub.publish(cloud(scan, start_ns + int((lap * gap_s + 0.1 * i) * SECOND)))
            count += 1
            time.sleep(period_s)
    return count


ALL_LOOPS = "max_loop_rate_hz:=0.0"  # these tests publish 10 scans a second and want every loop
NO_DROP = "queue_size:=100"  # ... and every scan processed: the default queue of 5 drops the oldest under CI load
DEEP = "qos_overrides./points.subscription.depth:=100"  # nor may the reader's history (sensor-data QoS: keep last 5)


def lio_sam_subscription(client: RosClient) -> list:
    """What LIO-SAM's mapOptimization receives on lio_loop/loop_closure_detection: its QoS (best effort, keep last 1)
    and its handler's rule (`if (loopMsg->data.size() != 2) return;`)."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    accepted: list = []
    qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
    client.node.create_subscription(Float64MultiArray, "/lio_loop/loop_closure_detection",
                                    lambda m: accepted.append(tuple(m.data)) if len(m.data) == 2 else None, qos)
    return accepted


def test_node_reports_revisits_that_lio_sam_accepts(node_factory, client, kitti_scans):
    lio_sam = lio_sam_subscription(client)
    node = node_factory("-p", RELIABLE, "-p", DEEP, "-p", ALL_LOOPS, "-p", NO_DROP,
                        "-r", "loop_closures:=/lio_loop/loop_closure_detection")
    assert client.wait_for_subscriber(), node.output()
    start = 1_700_000_000 * SECOND
    sent = publish_laps(client, kitti_scans, laps=2, start_ns=start)
    diag = client.wait_until(lambda d: d["scans_processed"] == str(sent), timeout=60)
    assert diag["scans_processed"] == str(sent), node.output()
    n = len(kitti_scans)
    edges = client.wait_for_loops(n)
    assert [(e.query_id, e.match_id) for e in edges] == [(n + i, i) for i in range(n)]
    deadline = time.monotonic() + 10
    while len(lio_sam) < n and time.monotonic() < deadline:
        time.sleep(0.1)
    published = {(start + int((lap * 40.0 + 0.1 * i) * SECOND)) * 1e-9 for lap in range(2) for i in range(n)}
    assert len(lio_sam) == n
    for query, match in lio_sam:  # exactly two values, the stamps of two published scans, 40 s apart
        assert min(abs(query - p) for p in published) < 1e-6 and min(abs(match - p) for p in published) < 1e-6
        assert query - match == pytest.approx(40.0, abs=1e-3)
    for e in edges:  # the same scan twice: ICP finds the identity, with a covariance
        assert e.verified and e.fitness > 0.9
        np.testing.assert_allclose(e.T_match_query, np.eye(4), atol=0.05)
        assert np.all(np.linalg.eigvalsh(e.covariance) > 0)
    assert diag["keyframes"] == str(sent) and diag["database_size"] == str(sent)
    assert node.stop() == 0


def test_remapped_points_topic_and_params_file_with_override(ros_domain, node_factory, kitti_scans):
    params = REPO / "config" / "scan_context.yaml"
    node = node_factory("--params-file", str(params), "-p", "exclusion_window_s:=15.0", "-p", ALL_LOOPS, "-p", NO_DROP,
                        "-r", "points:=/velodyne_points",
                        "-p", "qos_overrides./velodyne_points.subscription.reliability:=reliable")
    assert node.wait_for_output("listening on /velodyne_points"), node.output()
    assert "exclusion window 15.0 s" in node.output() and "threshold 0.13" in node.output()
    c = RosClient(points_topic="/velodyne_points")
    try:
        assert c.wait_for_subscriber()
        sent = publish_laps(c, kitti_scans[:3], laps=2, start_ns=0, gap_s=20.0)  # 20 s > the 15 s window
        c.wait_until(lambda d: d["scans_processed"] == str(sent), timeout=60)
        assert len(c.wait_for_loops(3)) == 3
    finally:
        c.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-p", "model:=no_such_model"], "unknown model 'no_such_model'"),
        (["-p", "distance_threshold:=0.0"], "distance_threshold must be positive"),
        (["-p", "distance_threshold:=-0.5"], "distance_threshold must be positive"),
        (["-p", "checkpoint:=/nonexistent/model.pt"], "checkpoint '/nonexistent/model.pt' does not exist"),
        (["-p", "preprocessing.max_range_m:=-1.0"], "max_range_m"),
        (["-p", "top_k:=many"], "parameter top_k"),
        (["-p", "queue_size:=0"], "queue_size must be >= 1"),
    ],
)
def test_bad_parameters_stop_the_node_with_one_clear_message(ros_domain, args, message):
    result = run_node_to_exit(args)
    assert result.returncode != 0
    assert message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_a_mistyped_parameter_is_reported_not_silently_ignored(node_factory):
    node = node_factory("-p", "exclusion_window:=15.0")
    assert node.wait_for_output("listening on"), node.output()
    assert "ignoring unknown parameter(s) exclusion_window" in node.output()
    assert "exclusion window 30.0 s" in node.output()


def malformed_clouds(scan: Scan) -> dict[str, object]:
    """PointCloud2 messages real drivers (or broken bridges) send that cannot be decoded as declared."""
    from sensor_msgs.msg import PointField

    def variant(**changes):
        msg = cloud(scan, 5 * SECOND)
        for name, value in changes.items():
            setattr(msg, name, value)
        return msg

    good = cloud(scan, 5 * SECOND)
    no_xyz = [PointField(name=n, offset=o, datatype=PointField.FLOAT32, count=1) for n, o in (("a", 0), ("b", 4), ("c", 8))]
    unknown = [PointField(name=f.name, offset=f.offset, datatype=42 if f.name == "x" else f.datatype, count=1)
               for f in good.fields]
    return {
        "missing x/y/z": variant(fields=no_xyz),
        "data too short": variant(data=good.data[: len(good.data) // 2]),
        "point_step too small": variant(point_step=8, row_step=8 * good.width),
        "unknown datatype": variant(fields=unknown),
    }


def test_malformed_empty_and_nan_clouds_are_skipped_counted_and_the_node_goes_on(node_factory, client, kitti_scans):
    # novelty 0: the same scan twice with nothing between would otherwise count as a robot standing still
    # queue 20, reader depth 50: eight messages in 0.3 s must all reach the worker even on a loaded machine (a
    # fresh-clone CI run dropped one from the default queue of 5 while the worker was slow)
    node = node_factory("-p", RELIABLE, "-p", "exclusion_window_s:=1.0", "-p", "novelty_threshold:=0.0",
                        "-p", "queue_size:=20", "-p", "qos_overrides./points.subscription.depth:=50")
    assert client.wait_for_subscriber(), node.output()
    bad = malformed_clouds(kitti_scans[0])
    for msg in bad.values():
        client.points_pub.publish(msg)
        time.sleep(0.05)
    client.points_pub.publish(cloud(Scan(np.zeros((0, 3), np.float32)), 6 * SECOND))  # empty cloud
    nan = np.full((1000, 3), np.nan, np.float32)
    client.points_pub.publish(cloud(Scan(nan, intensity=np.zeros(1000, np.float32)), 7 * SECOND))  # NaN-only
    # then good scans: the same place twice, 10 s apart
    client.points_pub.publish(cloud(kitti_scans[0], 10 * SECOND))
    client.points_pub.publish(cloud(kitti_scans[0], 20 * SECOND))
    diag = client.wait_until(lambda d: d["keyframes"] == "2", timeout=60)
    assert diag["scans_dropped_queue_full"] == "0" and diag["scans_received"] == str(len(bad) + 4), diag
    assert diag["scans_malformed"] == str(len(bad)), node.output()
    assert diag["scans_rejected"] == "2"
    assert diag["keyframes"] == "2"
    assert diag["level"] == "1"  # WARN while problems were seen
    deadline = time.monotonic() + 10
    while not client.loops and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(client.loops) == 1
    log = node.output()
    for text in ("no x/y/z field", "fewer than", "runs past point_step", "unknown datatype 42", "0 valid points",
                 "1000 NaN/inf dropped"):
        assert text in log, f"no warning naming {text!r}:\n{log}"
    assert node.proc.poll() is None


def test_overload_drops_the_oldest_scans_and_keeps_memory_flat(node_factory, client, kitti_scans):
    # RANSAC scored on 20k points of every full scan makes the node slower than the flood below. The reader keeps
    # 30 (sensor-data QoS: 5): a node whose executor gets little of a loaded CPU during the flood was handed only 10
    # scans in a CI run; the reader's last 30 still reach it after the flood, in bursts its queue of 3 cannot hold.
    node = node_factory("-p", RELIABLE, "-p", "qos_overrides./points.subscription.depth:=30", "-p", "queue_size:=3",
                        "-p", "preprocessing.ground_removal:=ransac", "-p", "preprocessing.ground_fit_points:=20000")
    assert client.wait_for_subscriber(), node.output()
    msg = cloud(kitti_scans[0], 0)
    rss = []
    for i in range(300):
        msg.header.stamp.sec = i
        client.points_pub.publish(msg)
        if i % 100 == 99:
            rss.append(node.rss_mb())
        time.sleep(0.002)
    time.sleep(2.0)  # let DDS deliver what it will; the reader's own history may drop some before the node sees them

    def settled(d: dict[str, str]) -> bool:
        return d["queue_length"] == "0" and int(d["scans_processed"]) + int(d["scans_dropped_queue_full"]) == int(
            d["scans_received"])

    diag = client.wait_until(settled, timeout=120)
    received, dropped, processed = (int(diag[k]) for k in ("scans_received", "scans_dropped_queue_full", "scans_processed"))
    assert settled(diag), diag
    assert received > 20 and dropped > 0 and processed < received
    # 300 queued clouds would be ~550 MB; a bounded queue keeps the node's memory where it was
    assert rss[-1] - rss[0] < 100, rss
    assert node.stop() == 0


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_database_saved_on_shutdown_makes_earlier_keyframes_matchable_after_restart(ros_domain, node_factory, kitti_scans,
                                                                                    tmp_path, stop_signal):
    database = tmp_path / "keyframes.lprdb"
    n = len(kitti_scans)
    first = node_factory("-p", RELIABLE, "-p", DEEP, "-p", f"database_path:={database}", log="first.log")
    c = RosClient()
    try:
        assert c.wait_for_subscriber()
        # 5 Hz, not 10: this test is about the save, and a node slowed by a loaded machine drops its oldest queued scans
        sent = publish_laps(c, kitti_scans, laps=1, start_ns=100 * SECOND, period_s=0.2)
        diag = c.wait_until(lambda d: d["database_size"] == str(sent), timeout=60)
        assert diag["database_size"] == str(sent), diag  # which scans went where, if one is missing
    finally:
        c.close()
    assert first.stop(stop_signal) == 0
    assert database.exists(), first.output()
    assert f"saved {n} keyframes" in first.output()

    second = node_factory("-p", RELIABLE, "-p", DEEP, "-p", ALL_LOOPS, "-p", f"database_path:={database}", log="second.log")
    c = RosClient()
    try:
        assert c.wait_for_subscriber() and second.wait_for_output("listening on")
        assert f"with {n} keyframes" in second.output()
        # restarted a second later: the first session's last keyframes lie inside the exclusion window, no loops
        publish_laps(c, kitti_scans[-2:], laps=1, start_ns=101 * SECOND)
        c.wait_until(lambda d: d["database_size"] == str(n + 2), timeout=60)
        # a later drive through the same street matches the first session's keyframes at once
        publish_laps(c, kitti_scans[:2], laps=1, start_ns=200 * SECOND)
        edges = c.wait_for_loops(2, timeout=30)
        assert [(e.query_id, e.match_id) for e in edges] == [(n + 2, 0), (n + 3, 1)]
        assert all(e.match_session < e.query_session for e in edges)
    finally:
        c.close()
    assert second.stop() == 0


def test_a_failing_save_is_reported_and_detection_goes_on(node_factory, client, kitti_scans, tmp_path):
    folder = tmp_path / "maps"
    folder.mkdir()
    node = node_factory("-p", RELIABLE, "-p", DEEP, "-p", ALL_LOOPS, "-p", NO_DROP,
                        "-p", f"database_path:={folder / 'keyframes.lprdb'}",
                        "-p", "autosave_period_s:=0.3")
    assert client.wait_for_subscriber(), node.output()
    shutil.rmtree(folder)
    folder.write_text("a file where the database's folder was")  # saving cannot work any more
    sent = publish_laps(client, kitti_scans, laps=2, start_ns=0)
    diag = client.wait_until(lambda d: d["scans_processed"] == str(sent) and int(d["errors"]) > 0, timeout=60)
    assert int(diag["errors"]) > 0 and diag["scans_processed"] == str(sent), node.output()
    assert len(client.wait_for_loops(len(kitti_scans))) == len(kitti_scans)  # loops are still found and published
    assert node.stop() == 1  # and the failed final save is an error exit, with the reason logged
    assert "could not save the keyframe database" in node.output()


def test_corrupt_database_is_kept_aside_and_the_node_starts_empty(node_factory, tmp_path):
    database = tmp_path / "keyframes.npz"
    database.write_bytes(b"PK\x03\x04 this is not a keyframe database")
    node = node_factory("-p", f"database_path:={database}")
    assert node.wait_for_output("listening on"), node.output()
    log = node.output()
    assert "with 0 keyframes" in log
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("keyframes.npz.corrupt")]
    assert len(aside) == 1 and aside[0].read_bytes() == b"PK\x03\x04 this is not a keyframe database"
    assert "corrupt" in log.lower()
    assert node.stop() == 0
    assert (database / "manifest.json").is_file()  # the new, valid database saved on shutdown


def test_database_of_another_configuration_is_refused_not_overwritten(ros_domain, tmp_path, kitti_scans):
    from lpr_core.config import load_detector_config
    from lpr_core.detector import LoopClosureDetector

    database = tmp_path / "keyframes.lprdb"
    other = LoopClosureDetector(load_detector_config(overrides={"scan_context.num_sectors": 120}))
    other.process(kitti_scans[0])
    other.save(str(database))

    def contents() -> dict[str, bytes]:
        return {str(p.relative_to(database)): p.read_bytes() for p in sorted(database.rglob("*")) if p.is_file()}

    before = contents()
    result = run_node_to_exit(["-p", f"database_path:={database}"])
    assert result.returncode != 0
    assert "preprocessing hash" in result.stderr
    assert contents() == before


def test_markers_join_the_odometry_positions_of_each_loop_and_bad_odometry_is_counted(node_factory, client, kitti_scans):
    from visualization_msgs.msg import MarkerArray

    from lpr_ros.messages import rclpy_kit
    from msg_adapters.odometry import pose_to_odometry

    markers: list[MarkerArray] = []
    client.node.create_subscription(MarkerArray, "/loop_closure_node/markers", markers.append, 10)
    node = node_factory("-p", RELIABLE, "-p", "markers_max_edges:=1")
    assert client.wait_for_subscriber(), node.output()
    deadline = time.monotonic() + 30  # the odometry subscription is discovered on its own: the first pose must not be lost
    while client.odom_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    kit = rclpy_kit()
    broken = pose_to_odometry(np.eye(4), kit, 50 * SECOND, frame_id="map")
    broken.pose.pose.orientation.w = float("nan")  # a driver's uninitialised pose: skipped and counted
    client.odom_pub.publish(broken)
    for lap, stamp_s in enumerate((100.0, 200.0, 300.0)):
        pose = np.eye(4)
        pose[:3, 3] = ((0.0, 4.0, 2.0)[lap], 5.0, 0.0)  # odometry drifted 4 m between the laps (within odometry_slack_m)
        client.odom_pub.publish(pose_to_odometry(pose, kit, int(stamp_s * SECOND), frame_id="map"))
        time.sleep(0.2)
        client.points_pub.publish(cloud(kitti_scans[0], int(stamp_s * SECOND)))
        time.sleep(0.3)
    deadline = time.monotonic() + 20
    while len(markers) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(markers) == 2, node.output()
    edge = markers[0].markers[0]
    assert edge.header.frame_id == "map"
    assert (edge.header.stamp.sec, edge.header.stamp.nanosec) == (200, 0)  # the query scan's stamp, not wall time
    assert [(p.x, p.y) for p in edge.points] == [(4.0, 5.0), (0.0, 5.0)]  # query then match
    newest = markers[1].markers[0]
    assert (newest.header.stamp.sec, len(newest.points)) == (300, 2)  # markers_max_edges 1: only the newest edge
    assert (newest.points[0].x, newest.points[0].y) == (2.0, 5.0)
    diag = client.wait_until(lambda d: d["odometry_received"] == "3" and d["odometry_malformed"] == "1", timeout=10)
    assert diag["odometry_received"] == "3" and diag["odometry_malformed"] == "1", diag


def stored_stamps(database: Path) -> list[int]:
    """The keyframe stamps (s) of the database on disk."""
    from lpr_core.database import KeyframeDatabase

    db = KeyframeDatabase.load(database)
    return [round(db.keyframe(i).stamp_ns / SECOND) for i in range(len(db))]


def test_services_save_clear_and_pause(node_factory, client, tmp_path):
    from std_srvs.srv import SetBool, Trigger

    database = tmp_path / "map.lprdb"
    scans = sim_scans()[:3]
    node = node_factory("-p", RELIABLE, "-p", DEEP, "-p", f"database_path:={database}", "-p", "autosave_period_s:=0.0",
                        "-p", "novelty_threshold:=0.0")
    assert client.wait_for_subscriber() and node.wait_for_output("listening on"), node.output()
    publish_laps(client, scans, laps=1, start_ns=0)
    client.wait_until(lambda d: d["database_size"] == "3", timeout=60)
    saved = client.call(Trigger, "/loop_closure_node/save_database")
    assert saved.success and "saved 3 keyframes" in saved.message, saved.message
    assert stored_stamps(database) == [0, 0, 0]

    paused = client.call(SetBool, "/loop_closure_node/pause", SetBool.Request(data=True))
    assert paused.success and "paused" in paused.message
    publish_laps(client, scans[:2], laps=1, start_ns=40 * SECOND)
    diag = client.wait_until(lambda d: d["scans_paused"] == "2", timeout=30)
    assert diag["scans_paused"] == "2" and diag["database_size"] == "3" and diag["paused"] == "true"
    assert not client.loop_rows()  # paused: no matching
    assert client.call(SetBool, "/loop_closure_node/pause", SetBool.Request(data=False)).success

    cleared = client.call(Trigger, "/loop_closure_node/clear_database")
    assert cleared.success and "cleared 3 keyframes" in cleared.message and "kept" in cleared.message
    publish_laps(client, scans, laps=1, start_ns=80 * SECOND)
    diag = client.wait_until(lambda d: d["database_size"] == "3" and d["scans_processed"] == "6", timeout=60)
    assert diag["autosave_suspended"] == "true" and not client.loop_rows()  # nothing left to match
    assert stored_stamps(database) == [0, 0, 0]  # the file is kept
    resumed = client.call(Trigger, "/loop_closure_node/save_database")
    assert resumed.success and "autosave resumed" in resumed.message
    assert stored_stamps(database) == [80, 80, 80]

    assert client.call(Trigger, "/loop_closure_node/clear_database").success
    assert node.stop() == 0
    assert stored_stamps(database) == [80, 80, 80]  # cleared and not saved since: kept on shutdown too
    assert "was cleared and not saved since" in node.output()


def test_diagnostics_count_over_a_window_check_the_rate_and_go_stale(node_factory, client):
    scan = sim_scans()[0]
    node = node_factory("-p", RELIABLE, "-p", "diagnostics.window_s:=2.0", "-p", "diagnostics.stale_timeout_s:=1.5",
                        "-p", "diagnostics.min_rate_hz:=2.0", "-p", "diagnostics.max_rate_hz:=100.0",
                        "-p", "diagnostics_period_s:=0.25")
    assert client.wait_for_subscriber() and node.wait_for_output("listening on"), node.output()
    stale = client.wait_until(lambda d: d["level"] == "3", timeout=30)
    assert stale["level"] == "3" and "no scan received yet" in stale["message"]  # STALE before the first scan
    rate = client.wait_until(lambda d: True, status_name="points topic status")
    assert rate["level"] == "2" and rate["message"] == "No events recorded."

    client.points_pub.publish(malformed_clouds(scan)["missing x/y/z"])
    stamp = 0
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        client.points_pub.publish(cloud(scan, stamp))
        stamp += SECOND // 10
        time.sleep(0.1)
    warn = client.wait_until(lambda d: d["level"] == "1", timeout=10)
    assert warn["level"] == "1" and warn["malformed_in_window"] == "1" and "no x/y/z field" in warn["message"], warn
    assert warn["hardware_id"] == "velodyne"  # the LiDAR frame
    rate = client.wait_until(lambda d: d["level"] == "0", status_name="points topic status", timeout=10)
    assert rate["message"] == "Desired frequency met" and 2.0 < float(rate["Actual frequency (Hz)"]) < 100.0, rate

    deadline = time.monotonic() + 4.0  # good scans for longer than the window: the malformed one ages out
    while time.monotonic() < deadline:
        client.points_pub.publish(cloud(scan, stamp))
        stamp += SECOND // 10
        time.sleep(0.1)
    ok = client.wait_until(lambda d: d["level"] == "0", timeout=10)
    assert ok["level"] == "0" and ok["scans_malformed"] == "1" and ok["malformed_in_window"] == "0", ok
    assert float(ok["latency_p50_ms"]) >= float(ok["processing_p50_ms"]) > 0
    stale = client.wait_until(lambda d: d["level"] == "3", timeout=10)  # scans stop: STALE after the timeout
    assert stale["level"] == "3" and "no scan received on /points" in stale["message"]


def test_a_clock_jumping_back_starts_a_new_session_with_a_warning(node_factory, client):
    scans = sim_scans()[:3]
    node = node_factory("-p", RELIABLE, "-p", DEEP, "-p", ALL_LOOPS, "-p", "novelty_threshold:=0.0")
    assert client.wait_for_subscriber() and node.wait_for_output("listening on"), node.output()
    publish_laps(client, scans, laps=1, start_ns=100 * SECOND)
    publish_laps(client, scans, laps=1, start_ns=10 * SECOND)  # a bag looped: the stamps start over
    diag = client.wait_until(lambda d: d["scans_processed"] == "6", timeout=60)
    assert diag["new_sessions"] == "1" and diag["session"] == "1", diag
    assert "the clock jumped back from 100.200 s to 10.000 s: starting session 1" in node.output()
    # the future is not matched against the past inside one session; the earlier session's keyframes still match
    edges = client.wait_for_loops(3, timeout=20)
    assert [(e.query_session, e.match_session) for e in edges] == [(1, 0)] * 3
    assert [(e.query_id, e.match_id) for e in edges] == [(3, 0), (4, 1), (5, 2)]


def test_a_second_sigint_during_the_final_save_lets_it_finish(node_factory, client, tmp_path):
    database = tmp_path / "map.lprdb"
    # a burst at 20 Hz: no scan may be dropped, neither by the node's queue nor by the reader's history (the sensor
    # QoS keeps the last 5, which a loaded CI machine's executor can fall behind)
    node = node_factory("-p", RELIABLE, "-p", DEEP, "-p",
                        f"database_path:={database}", "-p", "novelty_threshold:=0.0", "-p", "queue_size:=100")
    assert client.wait_for_subscriber() and node.wait_for_output("listening on"), node.output()
    sent = publish_laps(client, sim_scans(), laps=1, start_ns=0, period_s=0.05)
    diag = client.wait_until(lambda d: d["database_size"] == str(sent), timeout=60)
    assert diag["database_size"] == str(sent), diag  # every scan a keyframe before the Ctrl-C
    node.proc.send_signal(signal.SIGINT)
    assert node.wait_for_output(f"saving {sent} keyframes", timeout=30), node.output()
    if node.proc.poll() is None:
        node.proc.send_signal(signal.SIGINT)  # impatient: Ctrl-C again while it saves (or tears down after it)
    assert node.stop() == 0, node.output()  # logged ("finishing the save first") or ignored, never the end of it
    assert f"saved {sent} keyframes" in node.output()
    assert len(stored_stamps(database)) == sent
    assert not [p.name for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]  # nothing half written left
