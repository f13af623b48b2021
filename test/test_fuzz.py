"""Generated PointCloud2 messages (hypothesis; lpr_ros.benchmarks.soak's strategy): every one decodes to a sound
Scan or is refused with a MessageFormatError naming the problem, without a warning; and a running node takes a few
hundred of them without an error. `make soak` runs 10,000 (figures in the README); here 2,000 keep CI short."""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from lpr_core.errors import MessageFormatError
from lpr_core.scan import Scan
from lpr_ros.benchmarks.soak import check_scan, generated_clouds, pointcloud2_messages
from lpr_ros.messages import rclpy_kit
from msg_adapters.kit import rosbags_kit
from msg_adapters.pointcloud2 import pointcloud2_to_scan, scan_to_pointcloud2

IN_TEST = 2000
SECOND = 1_000_000_000
# derandomize: the same 2000 draws every run, so a failure in CI reproduces; `make soak` keeps drawing new ones
FUZZ = settings(max_examples=IN_TEST, deadline=None, database=None, derandomize=True,
                suppress_health_check=list(HealthCheck))


def decode_or_refuse(msg: Any) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning (NaN ring or time cast, overflow) fails the test
        try:
            scan = pointcloud2_to_scan(msg)
        except MessageFormatError as exc:
            assert str(exc), "a refusal must say what is wrong"
            return
    assert check_scan(scan) is None, check_scan(scan)


@FUZZ
@given(pointcloud2_messages(rosbags_kit(), bounded=False))
def test_any_rosbags_cloud_decodes_or_is_refused_with_a_message(msg: Any) -> None:
    decode_or_refuse(msg)


@settings(FUZZ, max_examples=IN_TEST // 4)
@given(pointcloud2_messages(rclpy_kit(), bounded=True))
def test_any_rclpy_cloud_decodes_or_is_refused_with_a_message(msg: Any) -> None:
    decode_or_refuse(msg)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(offset=-1), "offset must be an integer from 0"),  # escaped as a bare ValueError before
        (dict(count=-2), "count must be an integer from 0"),
        (dict(datatype=2**40), "datatype must be an integer"),
    ],
)
def test_negative_or_huge_field_values_are_refused_by_name(change: dict, message: str) -> None:
    kit = rosbags_kit()
    msg = scan_to_pointcloud2(Scan(np.ones((4, 3), np.float32), stamp_ns=SECOND), kit)
    first = msg.fields[0]
    msg.fields[0] = kit.new("sensor_msgs/msg/PointField", name=first.name, offset=change.get("offset", first.offset),
                            datatype=change.get("datatype", first.datatype), count=change.get("count", first.count))
    with pytest.raises(MessageFormatError, match=message):
        pointcloud2_to_scan(msg)


@pytest.mark.parametrize(("name", "value"), [("width", -1), ("height", 2**32), ("point_step", 0), ("row_step", -5)])
def test_impossible_sizes_are_refused_by_name(name: str, value: int) -> None:
    kit = rosbags_kit()
    msg = scan_to_pointcloud2(Scan(np.ones((4, 3), np.float32), stamp_ns=SECOND), kit)
    msg.height = 2 if name == "row_step" else msg.height
    setattr(msg, name, value)
    with pytest.raises(MessageFormatError, match=name):
        pointcloud2_to_scan(msg)


def test_a_negative_stamp_is_refused() -> None:
    msg = scan_to_pointcloud2(Scan(np.ones((4, 3), np.float32), stamp_ns=0), rosbags_kit())
    msg.header.stamp.sec = -467368  # a broken bridge; seeding and keyframe stamps assume ROS time >= 0
    with pytest.raises(MessageFormatError, match=r"header\.stamp is negative"):
        pointcloud2_to_scan(msg)


def test_float64_coordinates_beyond_float32_are_dropped_without_warnings() -> None:
    # found by a random draw of the fuzz test above: casting 1.65e40 to float32 raised numpy's overflow warning
    from msg_adapters.pointcloud2 import records_to_pointcloud2

    records = np.zeros(3, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    records["x"] = [1.0, 1.65e40, -1e300]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scan = pointcloud2_to_scan(records_to_pointcloud2(records, rosbags_kit(), SECOND, "lidar"))
    assert scan.points.tolist() == [[1.0, 0.0, 0.0]]
    assert scan.points.dtype == np.float32


def test_nan_and_huge_ring_and_time_values_decode_without_warnings() -> None:
    from lpr_core.io.point_fields import ABSOLUTE_TIME_AFTER_S

    records = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<f4"), ("time", "<f8")])
    records["x"] = 1.0
    records["ring"] = [np.nan, np.inf, -3.0, 7.0]
    records["time"] = [np.nan, np.inf, 1e300, 0.05]
    from msg_adapters.pointcloud2 import records_to_pointcloud2

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scan = pointcloud2_to_scan(records_to_pointcloud2(records, rosbags_kit(), SECOND, "lidar"))
    assert scan.ring.tolist() == [0, 0, 0, 7]
    assert np.isfinite(scan.time).all() and np.abs(scan.time).max() <= ABSOLUTE_TIME_AFTER_S


def test_a_running_node_takes_generated_clouds_without_an_error(ros_domain, tmp_path) -> None:
    from lpr_ros.live import NodeProcess, RosClient

    generated = generated_clouds(rclpy_kit(), 300)
    node = NodeProcess(["-p", "qos_overrides./points.subscription.reliability:=reliable",
                        "-p", "qos_overrides./points.subscription.depth:=1000", "-p", "queue_size:=1000",
                        "-p", "diagnostics.window_s:=600.0", "-p", "verification:=none"], tmp_path / "node.log")
    client = RosClient()
    try:
        assert client.wait_for_subscriber() and node.wait_for_output("listening on"), node.output()
        for msg in generated:
            client.points_pub.publish(msg)
            time.sleep(0.005)
        points = np.random.default_rng(0).uniform(-30, 30, (5000, 3)).astype(np.float32)
        client.points_pub.publish(scan_to_pointcloud2(Scan(points, stamp_ns=5 * SECOND, frame_id="velodyne"), rclpy_kit()))
        total = len(generated) + 1
        diag = client.wait_until(lambda d: int(d["scans_processed"]) + int(d["scans_malformed"]) >= total, timeout=120)
        assert int(diag["scans_received"]) == total, diag
        assert int(diag["scans_processed"]) + int(diag["scans_malformed"]) == total
        assert diag["errors"] == "0" and int(diag["keyframes"]) >= 1, diag  # the good scan after them still counts
        assert node.proc.poll() is None
    finally:
        client.close()
    assert node.stop() == 0
    assert "Traceback" not in node.output()
