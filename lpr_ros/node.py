"""loop_closure_node: LiDAR loop-closure detection as a ROS 2 node.

Subscribes `points` (sensor_msgs/PointCloud2) and optionally `odom` (nav_msgs/Odometry), both sensor-data QoS
with the ROS 2 QoS overrides enabled; `image` and `camera_info` when the model needs a camera. Publishes
`loop_closures` (std_msgs/Float64MultiArray, exactly [query_stamp, match_stamp]: LIO-SAM's layout),
`loop_closure_edges` (the verified edge: ids, sessions, relative pose and covariance; msg_adapters.loops),
`~/markers`, `~/relocalization` (a verified match into an earlier session with a stored pose) and `/diagnostics`.
Services `~/save_database`, `~/clear_database` (std_srvs/Trigger) and `~/pause` (std_srvs/SetBool). Parameters are
typed and described, the ones that fix the database read-only, the rest settable at runtime (lpr_ros.node_params).
The subscription callbacks only queue messages: conversion, preprocessing, the descriptor and verification run
on a worker thread, so the executor never blocks (lpr_ros.node_core, shared with loop_closure_lifecycle_node).

    loop_closure_node --ros-args -p model:=scan_context -p exclusion_window_s:=15 -r points:=/velodyne_points
"""

from __future__ import annotations

import sys
from typing import Any

from rclpy.node import Node

from lpr_ros.node_core import LoopClosureCore, run_node


class LoopClosureNode(Node):
    """The plain node: configured and active from the start, saved on exit."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__("loop_closure_node", automatically_declare_parameters_from_overrides=True, **node_kwargs)
        self.core = LoopClosureCore(self)
        self.core.configure()
        self.core.activate()
        self.get_logger().info(self.core.describe())

    def finish(self) -> bool:
        """Stop the worker after the scan in hand, let a running autosave finish, then save the database; False when
        the save failed."""
        self.core.stop_worker()
        return self.core.save_on_exit()


def main(argv: list[str] | None = None) -> int:
    return run_node(LoopClosureNode, "loop_closure_node", argv)


if __name__ == "__main__":
    sys.exit(main())
