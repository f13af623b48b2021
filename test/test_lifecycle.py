"""loop_closure_lifecycle_node through its lifecycle services over DDS: configure loads, activate subscribes and
detects, deactivate stops and saves, cleanup releases, shutdown saves and ends the process."""

from __future__ import annotations

import functools
import time
from pathlib import Path

import pytest

from lpr_core.database import KeyframeDatabase
from lpr_core.scan import Scan
from lpr_ros.live import NodeProcess, RosClient

SECOND = 1_000_000_000
NODE = "/loop_closure_lifecycle_node"
RELIABLE = "qos_overrides./points.subscription.reliability:=reliable"


@functools.cache
def sim_scans() -> list[Scan]:
    from lpr_core.sim import SimConfig, simulate_drive

    drive = simulate_drive(SimConfig(seed=2, scans=3, camera=False))
    return [drive.frame(i).scan for i in range(3)]


def publish_lap(client: RosClient, start_s: float) -> None:
    from lpr_ros.messages import rclpy_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    for i, scan in enumerate(sim_scans()):
        stamped = Scan(scan.points, stamp_ns=int((start_s + 0.1 * i) * SECOND), frame_id="velodyne")
        client.points_pub.publish(scan_to_pointcloud2(stamped, rclpy_kit()))
        time.sleep(0.1)


@pytest.fixture
def lifecycle_node(ros_domain, tmp_path: Path):
    started: list[NodeProcess] = []

    def start(*ros_args: str) -> NodeProcess:
        node = NodeProcess(list(ros_args), tmp_path / f"lifecycle{len(started)}.log", executable="loop_closure_lifecycle_node")
        started.append(node)
        return node

    yield start
    for node in started:
        node.stop()


def test_lifecycle_transitions_load_detect_save_and_release(lifecycle_node, tmp_path: Path):
    from std_srvs.srv import Trigger

    database = tmp_path / "map.lprdb"
    node = lifecycle_node("-p", RELIABLE, "-p", f"database_path:={database}", "-p", "max_loop_rate_hz:=0.0",
                          "-p", "novelty_threshold:=0.0", "-p", "exclusion_window_s:=10")
    client = RosClient()
    try:
        assert node.wait_for_output("waiting for the configure transition"), node.output()
        assert client.lifecycle_state(NODE) == "unconfigured"
        assert client.points_pub.get_subscription_count() == 0
        assert client.get_parameters(NODE, ["exclusion_window_s"]) == {"exclusion_window_s": 10.0}  # set before configure

        assert client.lifecycle(NODE, "configure") and client.lifecycle_state(NODE) == "inactive"
        assert "with 0 keyframes" in node.output()
        time.sleep(0.5)
        assert client.points_pub.get_subscription_count() == 0  # inactive: not subscribed

        assert client.lifecycle(NODE, "activate") and client.lifecycle_state(NODE) == "active"
        assert client.wait_for_subscriber(), node.output()
        publish_lap(client, 0.0)
        publish_lap(client, 20.0)
        diag = client.wait_until(lambda d: d["scans_processed"] == "6", timeout=60)
        assert diag["database_size"] == "6", diag
        assert [(e.query_id, e.match_id) for e in client.wait_for_loops(3)] == [(3, 0), (4, 1), (5, 2)]

        assert client.lifecycle(NODE, "deactivate") and client.lifecycle_state(NODE) == "inactive"
        assert len(KeyframeDatabase.load(database)) == 6  # deactivate saved
        deadline = time.monotonic() + 10
        while client.points_pub.get_subscription_count() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert client.points_pub.get_subscription_count() == 0  # unsubscribed
        saved = client.call(Trigger, f"{NODE}/save_database")  # services stay while configured
        assert saved.success, saved.message

        assert client.lifecycle(NODE, "cleanup") and client.lifecycle_state(NODE) == "unconfigured"
        assert "model and database released" in node.output()
        assert client.lifecycle(NODE, "configure")  # configure again: the saved keyframes come back
        assert "with 6 keyframes" in node.output()
        assert client.lifecycle(NODE, "activate")
        assert client.wait_for_subscriber()
        publish_lap(client, 40.0)  # matches the first session's keyframes
        client.wait_until(lambda d: d["database_size"] == "9", timeout=60)
        assert len(client.wait_for_loops(6)) == 6

        assert client.lifecycle(NODE, "shutdown")
    finally:
        client.close()
    node.proc.wait(timeout=30)  # finalized: the process ends by itself
    assert node.proc.returncode == 0, node.output()
    assert len(KeyframeDatabase.load(database)) == 9  # shutdown saved


def test_a_configure_that_cannot_load_fails_and_leaves_the_node_unconfigured(lifecycle_node, tmp_path: Path):
    from lpr_core.config import load_detector_config
    from lpr_core.detector import LoopClosureDetector

    database = tmp_path / "other.lprdb"  # a database of another Scan Context configuration
    other = LoopClosureDetector(load_detector_config(overrides={"scan_context.num_sectors": 120, "verification": "none"}))
    other.process(sim_scans()[0])
    other.save(str(database))
    node = lifecycle_node("-p", f"database_path:={database}")
    client = RosClient()
    try:
        assert node.wait_for_output("waiting for the configure transition"), node.output()
        assert not client.lifecycle(NODE, "configure")
        assert client.lifecycle_state(NODE) == "unconfigured"
        assert "configure failed" in node.output() and "preprocessing hash" in node.output()
        assert node.proc.poll() is None  # still there, for a configure with other parameters
    finally:
        client.close()
    assert node.stop() == 0
