"""loop_closure_node: LiDAR loop-closure detection as a ROS 2 node.

Subscribes `points` (sensor_msgs/PointCloud2, sensor-data QoS) and optionally `odom` (nav_msgs/Odometry).
Publishes `loop_closures` (std_msgs/Float64MultiArray: query stamp, match stamp, query id, match id, distance,
yaw; the first two as LIO-SAM reads them), `~/markers` (visualization_msgs/MarkerArray, when odometry gives
poses) and `/diagnostics`. The subscription callback only queues the message: conversion, preprocessing and
the descriptor run on a worker thread, so the executor never blocks.

    loop_closure_node --ros-args -p model:=scan_context -p exclusion_window_s:=15.0 -r points:=/velodyne_points
"""

from __future__ import annotations

import re
import sys
import threading
import time
import traceback
from collections import deque
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from lpr_core.config import NODE_PARAMS, DetectorConfig, model_defaults
from lpr_core.detector import LOOP_FIELDS, LoopCandidate, LoopClosureDetector, ScanResult
from lpr_core.errors import ConfigError, LprError, MessageFormatError
from lpr_core.queueing import LatestQueue, PoseBuffer
from lpr_core.timing import Timing
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.pointcloud2 import pointcloud2_to_scan

WARN_PERIOD_S = 5.0


def loop_closure_message(candidate: LoopCandidate) -> Float64MultiArray:
    """One candidate as LIO-SAM's Float64MultiArray: data[0] query stamp, data[1] match stamp (seconds), then
    ids, distance and yaw; each layout.dim label names the field at that index."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=name, size=1, stride=1) for name in LOOP_FIELDS]
    msg.data = candidate.to_data()
    return msg


def _node_params(params: dict[str, Any]) -> tuple[int, float]:
    """queue_size and diagnostics_period_s, checked like the detector's parameters."""
    try:
        queue_size, period = int(params["queue_size"]), float(params["diagnostics_period_s"])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"queue_size must be an integer and diagnostics_period_s a number: {exc}") from exc
    if queue_size < 1 or period <= 0:
        raise ConfigError(f"queue_size must be >= 1 and diagnostics_period_s > 0 (got {queue_size}, {period})")
    return queue_size, period


class LoopClosureNode(Node):
    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__("loop_closure_node", **node_kwargs)
        params = self._declare_parameters()
        self.config = DetectorConfig.from_params(params)
        self.queue_size, diagnostics_period_s = _node_params(params)
        self.detector, note = LoopClosureDetector.open(self.config)
        if note:
            self.get_logger().warning(note)
        self.database_path = self.config.database_path

        self.scans: LatestQueue[PointCloud2] = LatestQueue(self.queue_size)
        self.poses = PoseBuffer()
        self.counts = {"received": 0, "processed": 0, "keyframes": 0, "malformed": 0, "rejected": 0, "loops": 0, "errors": 0}
        self.latencies: deque[float] = deque(maxlen=200)
        self.last_problem = ""
        self._last_warn: dict[str, float] = {}
        self._save_lock = threading.Lock()
        self._loop_edges: list[tuple[np.ndarray, np.ndarray]] = []
        self.odom_frame = "odom"  # the markers' frame: that of the odometry messages

        self.loop_pub = self.create_publisher(Float64MultiArray, "loop_closures", 10)
        self.marker_pub = self.create_publisher(MarkerArray, "~/markers", 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # sensor-data QoS (best effort); `-p qos_overrides./points.subscription.reliability:=reliable` overrides it
        self.create_subscription(PointCloud2, "points", self._on_points, qos_profile_sensor_data,
                                 qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self.create_subscription(Odometry, "odom", self._on_odom, 50)
        self.create_timer(diagnostics_period_s, self._publish_diagnostics)

        self._running = True
        self._last_save = time.monotonic()
        self.worker = threading.Thread(target=self._work, name="lpr-detector", daemon=True)
        self.worker.start()
        self.get_logger().info(
            f"model {self.config.model}, threshold {self.config.distance_threshold}, exclusion window "
            f"{self.config.exclusion_window_s} s, database {self.database_path or '(in memory)'} with "
            f"{len(self.detector.database)} keyframes; listening on {self.resolve_topic_name('points')}")

    # -- parameters ---------------------------------------------------------------------------------------------
    def _declare_parameters(self) -> dict[str, Any]:
        """Declare `model`, then every parameter of config/<model>.yaml with those defaults; --ros-args and
        --params-file values override them. Numbers accept int or float (dynamic typing)."""
        loose = ParameterDescriptor(dynamic_typing=True)
        model = str(self.declare_parameter("model", DetectorConfig.model, loose).value)
        defaults = {**model_defaults(model), **NODE_PARAMS}
        defaults.pop("model", None)
        params: dict[str, Any] = {"model": model}
        for name, default in defaults.items():
            params[name] = self.declare_parameter(name, default, loose).value
        overrides = getattr(self, "_parameter_overrides", {})  # what --ros-args / --params-file set
        unknown = sorted(n for n in overrides if n not in params and n != "use_sim_time" and not n.startswith("qos_overrides."))
        if unknown:
            self.get_logger().warning(f"ignoring unknown parameter(s) {', '.join(unknown)}; "
                                      f"known: {', '.join(sorted(params))}")
        return params

    # -- callbacks (executor threads): cheap ----------------------------------------------------------------
    def _on_points(self, msg: PointCloud2) -> None:
        self.counts["received"] += 1
        self.scans.put(msg)

    def _on_odom(self, msg: Odometry) -> None:
        try:
            stamp_ns, pose = odometry_to_pose(msg)
        except MessageFormatError as exc:
            self._warn("odom", f"skipping odometry message: {exc}")
            return
        self.poses.add(stamp_ns, pose)
        self.odom_frame = msg.header.frame_id or self.odom_frame

    # -- worker thread: the heavy part ---------------------------------------------------------------------
    def _work(self) -> None:
        """Process queued scans and autosave; an unexpected error is logged and counted, never the end of the worker."""
        while self._running:
            msg = self.scans.get(timeout=0.2)
            try:
                if msg is not None:
                    self._process(msg)
                if self.config.autosave_period_s > 0 and time.monotonic() - self._last_save >= self.config.autosave_period_s:
                    self.save()
            except LprError as exc:
                self.counts["errors"] += 1
                self._warn("errors", f"{type(exc).__name__}: {exc}")
            except Exception:  # a bug must not silently stop loop detection: say so and go on with the next scan
                self.counts["errors"] += 1
                self._warn("errors", f"unexpected error while processing a scan:\n{traceback.format_exc()}")

    def _process(self, msg: PointCloud2) -> None:
        t0 = time.perf_counter()
        try:
            scan = pointcloud2_to_scan(msg)
        except MessageFormatError as exc:
            self.counts["malformed"] += 1
            self._warn("malformed", f"skipping malformed PointCloud2: {exc}")
            return
        pose = self.poses.pose_at(scan.stamp_ns)
        result: ScanResult = self.detector.process(scan, pose)
        self.counts["processed"] += 1
        if result.rejected:
            self.counts["rejected"] += 1
            self._warn("rejected", f"rejecting scan at {scan.stamp:.3f} s: {result.rejected}")
            return
        if result.keyframe_id is not None:
            self.counts["keyframes"] += 1
        for candidate in result.candidates:
            self.loop_pub.publish(loop_closure_message(candidate))
            self.counts["loops"] += 1
            self._add_marker_edge(candidate)
        self.latencies.append(time.perf_counter() - t0)

    def _warn(self, kind: str, text: str) -> None:
        """Each distinct problem (its message with the numbers taken out) is logged at most every WARN_PERIOD_S;
        the counts go to /diagnostics."""
        self.last_problem = text
        now = time.monotonic()
        problem = re.sub(r"[\d.]+", "#", text)
        if now - self._last_warn.get(problem, -1e9) >= WARN_PERIOD_S:
            self._last_warn[problem] = now
            self.get_logger().warning(f"{text} ({self.counts.get(kind, 0)} {kind} so far)")

    # -- outputs ---------------------------------------------------------------------------------------------
    def _add_marker_edge(self, candidate: LoopCandidate) -> None:
        query_pose, match_pose = self.detector.pose_of(candidate.query_id), self.detector.pose_of(candidate.match_id)
        if query_pose is None or match_pose is None:
            return
        self._loop_edges.append((query_pose[:3, 3], match_pose[:3, 3]))
        marker = Marker(ns="loop_closures", id=0, type=Marker.LINE_LIST, action=Marker.ADD)
        marker.header.frame_id = self.odom_frame
        marker.header.stamp = self.get_clock().now().to_msg()
        marker.scale.x = 0.3
        marker.color.r, marker.color.g, marker.color.a = 1.0, 0.2, 1.0
        marker.pose.orientation.w = 1.0
        marker.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for edge in self._loop_edges for p in edge]
        self.marker_pub.publish(MarkerArray(markers=[marker]))

    def _publish_diagnostics(self) -> None:
        latency = Timing.from_seconds(list(self.latencies))
        problems = self.counts["malformed"] + self.counts["rejected"] + self.counts["errors"] + self.scans.dropped
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if problems else DiagnosticStatus.OK,
            name=f"{self.get_name()}: loop closure detector",
            hardware_id=self.config.model,
            message=self.last_problem or "ok",
        )
        values = {
            "scans_received": self.counts["received"],
            "scans_processed": self.counts["processed"],
            "scans_dropped_queue_full": self.scans.dropped,
            "scans_malformed": self.counts["malformed"],
            "scans_rejected": self.counts["rejected"],
            "errors": self.counts["errors"],
            "keyframes": self.counts["keyframes"],
            "loop_closures": self.counts["loops"],
            "database_size": len(self.detector.database),
            "queue_length": len(self.scans),
            "latency_p50_ms": round(latency.p50_ms, 3),
            "latency_max_ms": round(latency.max_ms, 3),
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    def save(self) -> None:
        """Write the keyframe database atomically (temporary file, then rename)."""
        self._last_save = time.monotonic()
        if not self.database_path:
            return
        with self._save_lock:
            self.detector.save()

    def shutdown(self) -> bool:
        """Stop the worker after the scan in hand, then save the database; False when the save failed."""
        self._running = False
        self.scans.close()
        self.worker.join(timeout=30)
        try:
            self.save()
        except LprError as exc:
            self.get_logger().error(f"could not save the keyframe database: {exc}")
            return False
        if self.database_path:
            self.get_logger().info(f"saved {len(self.detector.database)} keyframes to {self.database_path}")
        return True


def main(argv: list[str] | None = None) -> int:
    rclpy.init(args=argv if argv is not None else sys.argv)
    try:
        node = LoopClosureNode()
    except LprError as exc:
        print(f"loop_closure_node: error: {exc}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    saved = False
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        saved = node.shutdown()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0 if saved else 1


if __name__ == "__main__":
    sys.exit(main())
