"""Parameters as ROS 2 users expect them: typed and described, ranged, read-only where they fix the database, an int
accepted for a double, runtime changes validated and applied (through rclpy's parameter services over DDS)."""

from __future__ import annotations

import functools
import time
from dataclasses import replace
from pathlib import Path

import pytest
from rcl_interfaces.msg import ParameterType

from lpr_core.config import load_detector_config
from lpr_core.detector import LoopClosureDetector
from lpr_core.errors import ConfigError
from lpr_core.scan import Scan
from lpr_ros.live import NodeProcess, RosClient

SECOND = 1_000_000_000
NODE = "/loop_closure_node"
RELIABLE = "qos_overrides./points.subscription.reliability:=reliable"


@functools.cache
def sim_scans() -> list[Scan]:
    from lpr_core.sim import SimConfig, simulate_drive

    drive = simulate_drive(SimConfig(seed=2, scans=3, camera=False))
    return [drive.frame(i).scan for i in range(3)]


@pytest.fixture
def rclpy_node(ros_domain):
    """An in-process rclpy node factory with given overrides (what --ros-args -p / --params-file would set)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    context = Context()
    rclpy.init(context=context, args=[])
    nodes = []

    def make(**overrides):
        node = Node("loop_closure_node", context=context, automatically_declare_parameters_from_overrides=True,
                    parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        nodes.append(node)
        return node

    yield make
    for node in nodes:
        node.destroy_node()
    context.try_shutdown()


def test_an_int_for_a_double_is_declared_as_a_double(rclpy_node):
    from rclpy.parameter import Parameter

    from lpr_ros.node_params import declare_parameters

    node = rclpy_node(exclusion_window_s=15, lidar_extrinsic=[0, 0, 0, 0, 0, 1], top_k=2)
    _, checked = declare_parameters(node)
    assert checked.config.exclusion_window_s == 15.0 and checked.config.lidar_extrinsic == (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert node.get_parameter("exclusion_window_s").type_ == Parameter.Type.DOUBLE
    assert node.get_parameter("exclusion_window_s").value == 15.0
    assert node.get_parameter("lidar_extrinsic").type_ == Parameter.Type.DOUBLE_ARRAY
    assert node.get_parameter("top_k").value == 2
    # every parameter the detector reads is declared, with a description
    for name in ("icp.min_structure_fitness", "preprocessing.ground_max_tilt_deg", "scan_context.num_candidates",
                 "diagnostics.window_s", "queue_size", "map_frame"):
        assert node.has_parameter(name) and node.describe_parameter(name).description, name


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"top_k": "lots"}, "parameter top_k must be an integer, not 'lots'"),
        ({"top_k": 1.5}, "parameter top_k must be an integer, not 1.5"),
        ({"exclusion_window_s": "long"}, "parameter exclusion_window_s must be a number"),
        ({"top_k": 1000}, "parameter top_k must be within [1, 100], not 1000"),
        ({"icp.max_rmse_m": 0.0}, "max_rmse_m must be positive"),
        ({"diagnostics.min_rate_hz": 20.0, "diagnostics.max_rate_hz": 10.0}, "is below diagnostics.min_rate_hz"),
    ],
)
def test_a_wrong_value_at_start_is_refused_with_its_reason(rclpy_node, overrides, message):
    from lpr_ros.node_params import declare_parameters

    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        declare_parameters(rclpy_node(**overrides))


def test_reconfigure_changes_what_runs_and_keeps_the_keyframe_policy_state():
    config = load_detector_config(overrides={"verification": "none", "keyframe_every_n": 2})
    detector = LoopClosureDetector(config)
    scans = sim_scans()
    for i, scan in enumerate(scans):
        detector.process(Scan(scan.points, stamp_ns=i * SECOND))
    count = detector.policy.count
    detector.reconfigure(replace(config, distance_threshold=0.3, top_k=5, keyframe_every_n=3, exclusion_window_s=1.0))
    assert (detector.threshold, detector.config.top_k, detector.policy.every_n) == (0.3, 5, 3)
    assert detector.policy.count == count  # the n-th scan rule goes on counting from where it was
    with pytest.raises(ConfigError, match="model_params cannot change while running"):
        detector.reconfigure(replace(config, model_params={"num_rings": 10}))
    with pytest.raises(ConfigError, match=r"icp\.voxel_size_m cannot change"):
        detector.reconfigure(replace(config, icp={**config.icp, "voxel_size_m": 1.0}))


def cloud(scan: Scan, stamp_ns: int):
    from lpr_ros.messages import rclpy_kit
    from msg_adapters.pointcloud2 import scan_to_pointcloud2

    return scan_to_pointcloud2(Scan(scan.points, stamp_ns=stamp_ns, frame_id="velodyne", intensity=scan.intensity), rclpy_kit())


def publish_lap(client: RosClient, start_s: float) -> None:
    for i, scan in enumerate(sim_scans()):
        client.points_pub.publish(cloud(scan, int((start_s + 0.1 * i) * SECOND)))
        time.sleep(0.1)


def test_parameters_described_ranged_read_only_and_changed_at_runtime_over_dds(ros_domain, tmp_path: Path):
    params = tmp_path / "params.yaml"  # what a user writes: ints for doubles, in a params file
    params.write_text("/**:\n  ros__parameters:\n    exclusion_window_s: 15\n    max_loop_rate_hz: 0\n")
    node = NodeProcess(["--params-file", str(params), "-p", RELIABLE, "-p", "novelty_threshold:=0"], tmp_path / "node.log")
    client = RosClient()
    try:
        assert client.wait_for_subscriber() and node.wait_for_output("listening on"), node.output()
        assert "exclusion window 15.0 s" in node.output()
        described = client.describe_parameters(NODE, ["distance_threshold", "top_k", "model", "preprocessing.max_range_m",
                                                      "icp.voxel_size_m", "icp.min_fitness", "queue_size"])
        threshold = described["distance_threshold"]
        assert threshold.type == ParameterType.PARAMETER_DOUBLE and not threshold.read_only and threshold.description
        assert (threshold.floating_point_range[0].from_value, threshold.floating_point_range[0].to_value) == (0.0, 100.0)
        assert (described["top_k"].integer_range[0].from_value, described["top_k"].integer_range[0].to_value) == (1, 100)
        assert described["icp.min_fitness"].floating_point_range[0].to_value == 1.0
        for name in ("model", "preprocessing.max_range_m", "icp.voxel_size_m"):
            assert described[name].read_only, name
            assert "fixes the keyframe database" in described[name].description
        assert not described["queue_size"].read_only

        results = client.set_parameters(NODE, {"distance_threshold": 1, "top_k": 2, "queue_size": 3})
        assert all(r.successful for r in results), [r.reason for r in results]
        assert client.get_parameters(NODE, ["distance_threshold", "top_k"]) == {"distance_threshold": 1.0, "top_k": 2}
        refused = {
            "model": "fgf_net",  # read-only
            "top_k": "lots",  # wrong type
            "exclusion_window_s": -1.0,  # out of range
            "icp.max_rmse_m": 0.0,  # the detector's own validation
        }
        for name, value in refused.items():
            (result,) = client.set_parameters(NODE, {name: value})
            assert not result.successful and result.reason, name
        assert "max_rmse_m must be positive" in client.set_parameters(NODE, {"icp.max_rmse_m": 0.0})[0].reason
        assert client.get_parameters(NODE, ["top_k", "model"]) == {"top_k": 2, "model": "scan_context"}

        # a runtime change takes effect: the same street 20 s later matches under the 15 s window, not under 100 s
        publish_lap(client, 0.0)
        publish_lap(client, 20.0)
        client.wait_until(lambda d: d["scans_processed"] == "6", timeout=60)
        assert len(client.wait_for_loops(3, timeout=10)) == 3
        assert all(r.successful for r in client.set_parameters(NODE, {"exclusion_window_s": 100}))
        publish_lap(client, 40.0)
        client.wait_until(lambda d: d["scans_processed"] == "9", timeout=60)
        time.sleep(1.0)
        assert len(client.loop_edges()) == 3, "a loop inside the new 100 s window was published"
        assert all(r.successful for r in client.set_parameters(NODE, {"exclusion_window_s": 30}))
        publish_lap(client, 80.0)
        client.wait_until(lambda d: d["scans_processed"] == "12", timeout=60)
        assert len(client.wait_for_loops(6, timeout=10)) == 6
    finally:
        client.close()
        assert node.stop() == 0
    assert "parameters changed: exclusion_window_s=100" in node.output()
