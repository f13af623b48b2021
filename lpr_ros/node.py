"""loop_closure_node: LiDAR loop-closure detection as a ROS 2 node.

Subscribes `points` (sensor_msgs/PointCloud2) and optionally `odom` (nav_msgs/Odometry), both sensor-data QoS
with the ROS 2 QoS overrides enabled; `image` and `camera_info` when the model needs a camera. Publishes
`loop_closures` (std_msgs/Float64MultiArray, exactly [query_stamp, match_stamp]: LIO-SAM's layout),
`loop_closure_edges` (the verified edge: ids, sessions, relative pose and covariance; msg_adapters.loops),
`~/markers`, `~/relocalization` (a verified match into an earlier session with a stored pose) and `/diagnostics`.
The subscription callbacks only queue messages: conversion, preprocessing, the descriptor and verification run
on a worker thread, so the executor never blocks.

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
from geometry_msgs.msg import Point, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from lpr_core.config import NODE_PARAMS, DetectorConfig, model_defaults
from lpr_core.detector import LoopClosureDetector, ScanResult
from lpr_core.errors import ConfigError, LprError, MessageFormatError
from lpr_core.loops import LoopCandidate
from lpr_core.queueing import LatestQueue
from lpr_core.scan import ns_to_stamp, stamp_to_ns
from lpr_core.sync import SensorInputs
from lpr_core.timing import Timing
from lpr_ros.messages import rclpy_kit
from msg_adapters.image import camera_info_to_intrinsics, image_to_rgb
from msg_adapters.loops import loop_closure_message, loop_edge_message
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.pointcloud2 import pointcloud2_to_scan

WARN_PERIOD_S = 5.0
MARKER_EDGES = 500  # ~/markers shows the newest this many loop edges


def _node_params(params: dict[str, Any]) -> tuple[int, float, float]:
    """queue_size, diagnostics_period_s and sync_wait_s, checked like the detector's parameters."""
    try:
        queue_size, period, wait = int(params["queue_size"]), float(params["diagnostics_period_s"]), float(params["sync_wait_s"])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"queue_size must be an integer, diagnostics_period_s and sync_wait_s numbers: {exc}") from exc
    if queue_size < 1 or period <= 0 or wait < 0:
        raise ConfigError(f"queue_size must be >= 1, diagnostics_period_s > 0 and sync_wait_s >= 0 "
                          f"(got {queue_size}, {period}, {wait})")
    return queue_size, period, wait


def _sensor_qos() -> dict[str, Any]:
    """Sensor-data QoS (best effort, as drivers and LIO-SAM publish) with the ROS 2 QoS overrides enabled."""
    return {"qos_profile": qos_profile_sensor_data, "qos_overriding_options": QoSOverridingOptions.with_default_policies()}


class LoopClosureNode(Node):
    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__("loop_closure_node", **node_kwargs)
        params = self._declare_parameters()
        self.config = DetectorConfig.from_params(params)
        self.queue_size, diagnostics_period_s, self.sync_wait_s = _node_params(params)
        self.map_frame = str(params["map_frame"])
        self.detector, note = LoopClosureDetector.open(self.config, warn=self.get_logger().warning)
        if note:
            self.get_logger().warning(note)
        self.database_path = self.config.database_path
        self.inputs = SensorInputs(self.config, self.detector.model.needs_camera)
        self.kit = rclpy_kit()

        self.scans: LatestQueue[PointCloud2] = LatestQueue(self.queue_size)
        self.counts = {"received": 0, "processed": 0, "keyframes": 0, "malformed": 0, "rejected": 0, "no_image": 0,
                       "loops": 0, "candidates_rejected": 0, "relocalizations": 0, "errors": 0}
        self.latencies: deque[float] = deque(maxlen=200)
        self.last_problem = ""
        self._last_warn: dict[str, float] = {}
        self._saver: threading.Thread | None = None
        self._loop_edges: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=MARKER_EDGES)

        self.loop_pub = self.create_publisher(Float64MultiArray, "loop_closures", 10)
        self.edge_pub = self.create_publisher(Float64MultiArray, "loop_closure_edges", 10)
        self.marker_pub = self.create_publisher(MarkerArray, "~/markers", 10)
        self.reloc_pub = self.create_publisher(PoseWithCovarianceStamped, "~/relocalization", 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # sensor-data QoS; `-p qos_overrides./points.subscription.reliability:=reliable` overrides it
        self.create_subscription(PointCloud2, "points", self._on_points, **_sensor_qos())
        self.create_subscription(Odometry, "odom", self._on_odom, **_sensor_qos())
        if self.inputs.camera is not None:
            self.create_subscription(Image, "image", self._on_image, **_sensor_qos())
            self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, **_sensor_qos())
        self.create_timer(diagnostics_period_s, self._publish_diagnostics)

        self._running = True
        self._last_save = time.monotonic()
        self.worker = threading.Thread(target=self._work, name="lpr-detector", daemon=True)
        self.worker.start()
        camera = f", camera on {self.resolve_topic_name('image')}" if self.inputs.camera is not None else ""
        self.get_logger().info(
            f"model {self.config.model}, threshold {self.detector.threshold:g}, exclusion window "
            f"{self.config.exclusion_window_s} s, verification {self.config.verification}, database "
            f"{self.database_path or '(in memory)'} with {len(self.detector.database)} keyframes; "
            f"listening on {self.resolve_topic_name('points')}{camera}")

    # -- parameters ---------------------------------------------------------------------------------------------
    def _declare_parameters(self) -> dict[str, Any]:
        """Declare `model`, then every parameter of config/<model>.yaml with those defaults; --ros-args and
        --params-file values override them. Numbers accept int or float (dynamic typing)."""
        loose = ParameterDescriptor(dynamic_typing=True)
        model = str(self.declare_parameter("model", DetectorConfig.model, loose).value)
        defaults = {**NODE_PARAMS, **model_defaults(model)}  # the params file's node settings win
        defaults.pop("model", None)
        params: dict[str, Any] = {"model": model}
        for name, default in defaults.items():
            value = self.declare_parameter(name, default, loose).value
            params[name] = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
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
        self.inputs.add_odometry(stamp_ns, pose, msg.header.frame_id, msg.child_frame_id)

    def _on_image(self, msg: Image) -> None:
        try:
            self.inputs.add_image(stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec), image_to_rgb(msg))
        except MessageFormatError as exc:
            self._warn("image", f"skipping image: {exc}")

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            intrinsics = camera_info_to_intrinsics(msg)
        except MessageFormatError as exc:
            self._warn("camera_info", f"skipping camera_info: {exc}")
            return
        self.inputs.add_intrinsics(intrinsics.K, intrinsics.D)

    # -- worker thread: the heavy part ---------------------------------------------------------------------
    def _work(self) -> None:
        """Process queued scans and autosave; an unexpected error is logged and counted, never the end of the worker."""
        while self._running:
            msg = self.scans.get(timeout=0.2)
            try:
                if msg is not None:
                    self._process(msg)
                if self.config.autosave_period_s > 0 and time.monotonic() - self._last_save >= self.config.autosave_period_s:
                    self._autosave()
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
        deadline = time.monotonic() + self.sync_wait_s  # the odometry (and image) stamped after the scan
        while self._running and not self.inputs.ready(scan) and time.monotonic() < deadline:
            time.sleep(0.002)
        if self.inputs.camera is not None:
            scan.camera, why = self.inputs.camera_frame(scan.stamp_ns)
            if scan.camera is None:
                self.counts["no_image"] += 1
                self._warn("no_image", f"skipping scan at {scan.stamp:.3f} s: {why}")
                return
        result: ScanResult = self.detector.process(scan, self.inputs.odometry_for(scan.frame_id))
        self.counts["processed"] += 1
        if result.new_session:
            self.get_logger().warning(result.new_session)
        if result.rejected:
            self.counts["rejected"] += 1
            self._warn("rejected", f"rejecting scan at {scan.stamp:.3f} s: {result.rejected}")
            return
        if result.keyframe_id is not None:
            self.counts["keyframes"] += 1
        self.counts["candidates_rejected"] += sum(not c.accepted for c in result.candidates)
        for loop in result.loops:
            self.loop_pub.publish(loop_closure_message(loop, self.kit))
            self.edge_pub.publish(loop_edge_message(loop, self.kit))
            self.counts["loops"] += 1
            self._add_marker_edge(loop)
            self._relocalize(loop)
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
    def _add_marker_edge(self, loop: LoopCandidate) -> None:
        query_pose, match_pose = self.detector.pose_of(loop.query_id), self.detector.pose_of(loop.match_id)
        if query_pose is None or match_pose is None or not (np.isfinite(query_pose).all() and np.isfinite(match_pose).all()):
            return
        self._loop_edges.append((query_pose[:3, 3], match_pose[:3, 3]))
        marker = Marker(ns="loop_closures", id=0, type=Marker.LINE_LIST, action=Marker.ADD)
        marker.header.frame_id = self.inputs.odom_frame or "odom"
        marker.header.stamp.sec, marker.header.stamp.nanosec = ns_to_stamp(loop.query_stamp_ns)
        marker.scale.x = 0.3
        marker.color.r, marker.color.g, marker.color.a = 1.0, 0.2, 1.0
        marker.pose.orientation.w = 1.0
        marker.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for edge in self._loop_edges for p in edge]
        self.marker_pub.publish(MarkerArray(markers=[marker]))

    def _relocalize(self, loop: LoopCandidate) -> None:
        """A verified match into an earlier session with a stored pose: the query's pose in that session's map."""
        if loop.match_session == loop.query_session or not loop.verified:
            return
        match_pose = self.detector.pose_of(loop.match_id)
        if match_pose is None or not np.isfinite(match_pose).all():
            return
        from lpr_core.relocalization import relocalization_pose

        pose, covariance = relocalization_pose(match_pose, loop.T_match_query, loop.covariance)
        msg = PoseWithCovarianceStamped()
        msg.header.frame_id = self.map_frame  # the frame the earlier session's poses were stored in
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(loop.query_stamp_ns)
        p, q = pose
        msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = (float(v) for v in p)
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        msg.pose.covariance = [float(v) for v in covariance.reshape(36)]
        self.reloc_pub.publish(msg)
        self.counts["relocalizations"] += 1

    def _publish_diagnostics(self) -> None:
        latency = Timing.from_seconds(list(self.latencies))
        problems = (self.counts["malformed"] + self.counts["rejected"] + self.counts["errors"] + self.counts["no_image"]
                    + self.scans.dropped)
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
            "scans_without_image": self.counts["no_image"],
            "errors": self.counts["errors"],
            "keyframes": self.counts["keyframes"],
            "loop_closures": self.counts["loops"],
            "candidates_rejected": self.counts["candidates_rejected"],
            "relocalizations": self.counts["relocalizations"],
            "database_size": len(self.detector.database),
            "queue_length": len(self.scans),
            "latency_p50_ms": round(latency.p50_ms, 3),
            "latency_max_ms": round(latency.max_ms, 3),
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    def _autosave(self) -> None:
        """Start writing a snapshot of the database on a saver thread (detection goes on meanwhile); a save still
        running is left to finish. Only what was added since the last save is written."""
        self._last_save = time.monotonic()
        if not self.database_path or (self._saver is not None and self._saver.is_alive()):
            return
        snapshot = self.detector.database.snapshot()

        def write() -> None:
            try:
                self.detector.database.write_snapshot(snapshot, self.database_path)
            except LprError as exc:
                self.counts["errors"] += 1
                self._warn("errors", f"autosave of {self.database_path} failed: {exc}")

        self._saver = threading.Thread(target=write, name="lpr-saver", daemon=True)
        self._saver.start()

    def save(self) -> None:
        """Write the keyframe database (what was added since the last save; atomic, crash-safe)."""
        self._last_save = time.monotonic()
        if self.database_path:
            self.detector.save()

    def shutdown(self) -> bool:
        """Stop the worker after the scan in hand, let a running autosave finish, then save the database; False when
        the save failed."""
        self._running = False
        self.scans.close()
        self.worker.join(timeout=30)
        if self._saver is not None:
            self._saver.join()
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
