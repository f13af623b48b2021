"""What loop_closure_node and loop_closure_lifecycle_node both run: one LoopClosureDetector behind a worker thread,
its parameters (lpr_ros.node_params), services, diagnostics and outputs, attached to an rclpy Node or LifecycleNode.

Stages (the lifecycle node maps them to its transitions; the plain node runs configure + activate at start):
- configure: load the model and the keyframe database; create the publishers and the services.
- activate: subscribe `points` (and `odom`, `image`, `camera_info`), start the worker and the /diagnostics timer.
- deactivate: unsubscribe, finish the scan in hand, stop the worker, let an autosave finish, save the database.
- cleanup: destroy publishers and services, release the detector.

Threads. Subscription callbacks only queue messages with their arrival time. The worker converts, preprocesses,
describes, queries and verifies, holding `lock` per scan; the services (`~/save_database`, `~/clear_database`)
take the same lock, so they act between two scans. A parameter change is validated in the executor thread and
applied by the worker before its next scan. Autosaves write a snapshot on a saver thread.

Services (std_srvs): `~/save_database` (Trigger: write what was added since the last save, and resume autosave),
`~/clear_database` (Trigger: forget every keyframe in memory; the file on disk is kept and autosave is suspended
until the next explicit save), `~/pause` (SetBool: true stops matching and adding, subscriptions stay and arrivals
are still counted; false resumes).

Diagnostics, after diagnostic_updater's conventions: one DiagnosticArray per period with
- `<node>: loop closure detector`: level from what happened in the last diagnostics.window_s (ERROR on errors, WARN
  on malformed, rejected or dropped scans, OK otherwise), STALE when no scan arrived for diagnostics.stale_timeout_s,
  totals and window counts, latency from message arrival to the end of its processing (queue wait included) and
  the worker's own time; hardware_id the LiDAR frame.
- `<node>: points topic status`: a frequency check of arrivals on `points` (diagnostic_updater's FrequencyStatus keys;
  ERROR "No events recorded", WARN "Frequency too low/high" outside the bounds widened by the tolerance).
"""

from __future__ import annotations

import re
import signal
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker, MarkerArray

from lpr_core.config import DetectorConfig
from lpr_core.database import KeyframeDatabase
from lpr_core.detector import LoopClosureDetector, ScanResult
from lpr_core.errors import ConfigError, LprError, MessageFormatError
from lpr_core.loops import LoopCandidate
from lpr_core.queueing import LatestQueue
from lpr_core.scan import ns_to_stamp, stamp_to_ns
from lpr_core.sync import SensorInputs
from lpr_ros.messages import rclpy_kit
from lpr_ros.node_params import Checked, NodeSettings, ParamSpec, as_declared_type, check, declare_parameters
from msg_adapters.image import camera_info_to_intrinsics, image_to_rgb
from msg_adapters.loops import loop_closure_message, loop_edge_message
from msg_adapters.odometry import odometry_to_pose
from msg_adapters.pointcloud2 import pointcloud2_to_scan

WARN_PERIOD_S = 5.0
DETECTOR_STATUS = "loop closure detector"
RATE_STATUS = "points topic status"
PROBLEMS = ("malformed", "rejected", "dropped", "no_image")  # WARN when any happened within the window
TOTALS = ("received", "processed", "keyframes", "malformed", "rejected", "no_image", "paused", "loops",
          "candidates_rejected", "relocalizations", "errors", "sessions", "odometry", "odometry_malformed", "odometry_late")


def sensor_qos() -> dict[str, Any]:
    """Sensor-data QoS (best effort, as drivers and LIO-SAM publish) with the ROS 2 QoS overrides enabled."""
    return {"qos_profile": qos_profile_sensor_data, "qos_overriding_options": QoSOverridingOptions.with_default_policies()}


class EventWindow:
    """Timestamps (monotonic s) of events by kind over the last window_s seconds, and latency samples likewise."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.events: dict[str, deque[float]] = {}
        self.latency: deque[tuple[float, float, float]] = deque()  # (end time, since arrival, worker time)
        self._lock = threading.Lock()

    def add(self, kind: str, now: float | None = None) -> None:
        with self._lock:
            self.events.setdefault(kind, deque()).append(time.monotonic() if now is None else now)

    def add_latency(self, since_arrival_s: float, worker_s: float) -> None:
        with self._lock:
            self.latency.append((time.monotonic(), since_arrival_s, worker_s))

    def prune(self, now: float) -> None:
        cutoff = now - self.window_s
        with self._lock:
            for times in self.events.values():
                while times and times[0] < cutoff:
                    times.popleft()
            while self.latency and self.latency[0][0] < cutoff:
                self.latency.popleft()

    def count(self, kind: str) -> int:
        with self._lock:
            return len(self.events.get(kind, ()))

    def latencies_ms(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            samples = np.array([(a, w) for _, a, w in self.latency], dtype=np.float64).reshape(-1, 2) * 1e3
        return samples[:, 0], samples[:, 1]


def _percentile(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values.size else float("nan")


class LoopClosureCore:
    """The detector node's machinery on `node` (an rclpy Node or LifecycleNode); see the module docstring."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.log = node.get_logger()
        self.specs: dict[str, ParamSpec]
        self.specs, self.checked = declare_parameters(node)  # ConfigError on a bad value
        self._pending: Checked | None = None
        self._pending_lock = threading.Lock()
        node.add_pre_set_parameters_callback(self._coerce_parameters)
        node.add_on_set_parameters_callback(self._validate_parameters)
        node.add_post_set_parameters_callback(self._accept_parameters)
        self.lifecycle = hasattr(node, "create_lifecycle_publisher")
        self.detector: LoopClosureDetector | None = None
        self.lock = threading.Lock()  # held by the worker per scan, and by the services
        self.counts = dict.fromkeys(TOTALS, 0)
        self.window = EventWindow(self.settings.window_s)
        self.last_problem = ""
        self.lidar_frame = ""
        self.paused = False
        self.autosave_suspended = False
        self.scans: LatestQueue[tuple[float, PointCloud2]] = LatestQueue(self.settings.queue_size)
        self._last_warn: dict[str, float] = {}
        self._saver: threading.Thread | None = None
        self._worker: threading.Thread | None = None
        self._running = False
        self._loop_edges: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.settings.markers_max_edges)
        self._publishers: list[Any] = []
        self._services: list[Any] = []
        self._subscriptions: list[Any] = []
        self._timer: Any = None
        self._started = time.monotonic()
        self._last_arrival: float | None = None
        self._dropped_seen = 0
        self.kit = rclpy_kit()

    @property
    def config(self) -> DetectorConfig:
        return self.checked.config

    @property
    def settings(self) -> NodeSettings:
        return self.checked.settings

    @property
    def database_path(self) -> str:
        return self.config.database_path

    # -- configure / activate / deactivate / cleanup ----------------------------------------------------------
    def configure(self) -> None:
        """Load the model and the database (LprError when they cannot be), create the publishers and services."""
        self.detector, note = LoopClosureDetector.open(self.config, warn=self.log.warning, inform=self.log.info)
        if note:
            self.log.warning(note)
        self.inputs = SensorInputs(self.config, self.detector.model.needs_camera)
        make = self.node.create_lifecycle_publisher if self.lifecycle else self.node.create_publisher
        self.loop_pub = make(Float64MultiArray, "loop_closures", 10)
        self.edge_pub = make(Float64MultiArray, "loop_closure_edges", 10)
        self.marker_pub = make(MarkerArray, "~/markers", 10)
        self.reloc_pub = make(PoseWithCovarianceStamped, "~/relocalization", 10)
        self.diag_pub = make(DiagnosticArray, "/diagnostics", 10)
        self._publishers = [self.loop_pub, self.edge_pub, self.marker_pub, self.reloc_pub, self.diag_pub]
        group = MutuallyExclusiveCallbackGroup()  # a save must not hold up the subscriptions (multi-threaded executor)
        self._services = [
            self.node.create_service(Trigger, "~/save_database", self._on_save, callback_group=group),
            self.node.create_service(Trigger, "~/clear_database", self._on_clear, callback_group=group),
            self.node.create_service(SetBool, "~/pause", self._on_pause, callback_group=group),
        ]

    def describe(self, listening: bool = True) -> str:
        """The start-up line: what runs, with which database (and listening where)."""
        camera = f", camera on {self.node.resolve_topic_name('image')}" if self.inputs.camera is not None else ""
        where = f"; listening on {self.node.resolve_topic_name('points')}{camera}" if listening else ""
        threshold = self.detector.threshold
        shown = f"{threshold:g}" if threshold is not None else "the one calibrated for the yaw_views the first keyframe chooses"
        return (f"model {self.config.model}, threshold {shown}, exclusion window "
                f"{self.config.exclusion_window_s} s, verification {self.config.verification}, database "
                f"{self.database_path or '(in memory)'} with {len(self.detector.database)} keyframes{where}")

    def activate(self) -> None:
        """Subscribe, start the worker and the diagnostics."""
        self.scans = LatestQueue(self.settings.queue_size)
        self._dropped_seen = 0
        self._started = time.monotonic()
        self._last_arrival = None
        self._subscriptions = [
            # sensor-data QoS; `-p qos_overrides./points.subscription.reliability:=reliable` overrides it
            self.node.create_subscription(PointCloud2, "points", self._on_points, **sensor_qos()),
            self.node.create_subscription(Odometry, "odom", self._on_odom, **sensor_qos()),
        ]
        if self.inputs.camera is not None:
            self._subscriptions += [
                self.node.create_subscription(Image, "image", self._on_image, **sensor_qos()),
                self.node.create_subscription(CameraInfo, "camera_info", self._on_camera_info, **sensor_qos()),
            ]
        self._timer = self.node.create_timer(self.settings.diagnostics_period_s, self.publish_diagnostics)
        self._running = True
        self._last_save = time.monotonic()
        self._worker = threading.Thread(target=self._work, name="lpr-detector", daemon=True)
        self._worker.start()

    def deactivate(self) -> bool:
        """Unsubscribe and stop the worker after the scan in hand, then save; False when the save failed."""
        for subscription in self._subscriptions:
            self.node.destroy_subscription(subscription)
        self._subscriptions = []
        if self._timer is not None:
            self.node.destroy_timer(self._timer)
            self._timer = None
        self.stop_worker()
        return self.save_on_exit()

    def cleanup(self) -> None:
        """Destroy publishers and services and release the detector (its model and database)."""
        for service in self._services:
            self.node.destroy_service(service)
        for publisher in self._publishers:
            if self.lifecycle:
                self.node.destroy_lifecycle_publisher(publisher)
            else:
                self.node.destroy_publisher(publisher)
        self._services, self._publishers = [], []
        self.detector = None
        self._loop_edges.clear()

    def stop_worker(self) -> None:
        """Stop the worker after the scan in hand and let a running autosave finish."""
        self._running = False
        self.scans.close()
        if self._worker is not None:
            self._worker.join(timeout=60)
            self._worker = None
        if self._saver is not None:
            self._saver.join()

    def save_on_exit(self) -> bool:
        """The save on deactivate, shutdown and exit; skipped (True) after ~/clear_database until an explicit save."""
        if self.detector is None or not self.database_path:
            return True
        if self.autosave_suspended:
            self.log.warning(f"the keyframe database was cleared and not saved since: {self.database_path} is kept "
                             f"as it was ({len(self.detector.database)} keyframes in memory not written)")
            return True
        n = len(self.detector.database)
        self.log.info(f"saving {n} keyframes to {self.database_path}")
        try:
            with self.lock:
                self._last_save = time.monotonic()
                self.detector.save()
        except LprError as exc:
            self.log.error(f"could not save the keyframe database: {exc}")
            return False
        self.log.info(f"saved {n} keyframes to {self.database_path}")
        return True

    # -- parameters (executor thread) --------------------------------------------------------------------------
    def _coerce_parameters(self, parameters: list[Parameter]) -> list[Parameter]:
        return [as_declared_type(self.specs.get(p.name), p) for p in parameters]

    def _changes(self, parameters: list[Parameter]) -> Checked | None:
        changes = {p.name: p.value for p in parameters if p.name in self.specs}
        if not changes:
            return None
        with self._pending_lock:
            base = (self._pending or self.checked).values
        typed = {name: self.specs[name].coerce(value) for name, value in changes.items()}
        return check(self.specs, {**base, **typed})

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        try:
            self._changes(parameters)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _accept_parameters(self, parameters: list[Parameter]) -> None:
        try:
            checked = self._changes(parameters)
        except ConfigError as exc:  # validated a moment ago; say so rather than raise into rclpy
            self.log.error(f"parameter change not applied: {exc}")
            return
        if checked is None:
            return
        with self._pending_lock:
            before = (self._pending or self.checked).settings
            self._pending = checked
        if checked.settings.diagnostics_period_s != before.diagnostics_period_s and self._timer is not None:
            self.node.destroy_timer(self._timer)
            self._timer = self.node.create_timer(checked.settings.diagnostics_period_s, self.publish_diagnostics)
        if self.detector is None or not self._running:
            self._apply_pending()
        self.scans.wake()
        names = ", ".join(f"{p.name}={p.value}" for p in parameters if p.name in self.specs)
        self.log.info(f"parameters changed: {names}")

    def _apply_pending(self) -> None:
        """Adopt a validated parameter change (worker thread, between scans)."""
        with self._pending_lock:
            checked, self._pending = self._pending, None
        if checked is None:
            return
        if self.detector is not None:
            self.detector.reconfigure(checked.config)
        self.scans.resize(checked.settings.queue_size)
        if checked.settings.markers_max_edges != self._loop_edges.maxlen:
            self._loop_edges = deque(self._loop_edges, maxlen=checked.settings.markers_max_edges)
        self.window.window_s = checked.settings.window_s
        self.checked = checked

    # -- callbacks (executor threads): cheap ----------------------------------------------------------------
    def _on_points(self, msg: PointCloud2) -> None:
        now = time.monotonic()
        self.counts["received"] += 1
        self.window.add("received", now)
        self._last_arrival = now
        self.lidar_frame = msg.header.frame_id or self.lidar_frame
        self.scans.put((now, msg))

    def _on_odom(self, msg: Odometry) -> None:
        try:
            stamp_ns, pose = odometry_to_pose(msg)
        except MessageFormatError as exc:
            self._count("odometry_malformed")
            self.warn("odometry_malformed", f"skipping odometry message: {exc}")
            return
        self.counts["odometry"] += 1
        self.inputs.add_odometry(stamp_ns, pose, msg.header.frame_id, msg.child_frame_id)

    def _on_image(self, msg: Image) -> None:
        try:
            self.inputs.add_image(stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec), image_to_rgb(msg))
        except MessageFormatError as exc:
            self.warn("image", f"skipping image: {exc}")

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            intrinsics = camera_info_to_intrinsics(msg)
        except MessageFormatError as exc:
            self.warn("camera_info", f"skipping camera_info: {exc}")
            return
        self.inputs.add_intrinsics(intrinsics.K, intrinsics.D)

    # -- services (their own callback group) ----------------------------------------------------------------
    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.detector is None or not self.database_path:
            response.success = False
            response.message = "database_path is not set: there is nothing to save to (start with -p database_path:=FILE)"
            return response
        t0 = time.perf_counter()
        try:
            with self.lock:
                if self._saver is not None:
                    self._saver.join()
                snapshot = self.detector.database.snapshot()
                self._last_save = time.monotonic()
            self.detector.database.write_snapshot(snapshot, self.database_path)  # detection goes on meanwhile
        except LprError as exc:
            self.counts["errors"] += 1
            self.window.add("errors")
            response.success, response.message = False, f"could not save {self.database_path}: {exc}"
            return response
        resumed = " (autosave resumed)" if self.autosave_suspended else ""
        self.autosave_suspended = False
        response.success = True
        response.message = f"saved {len(snapshot)} keyframes to {self.database_path} in {time.perf_counter() - t0:.2f} s{resumed}"
        self.log.info(response.message)
        return response

    def _on_clear(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.detector is None:
            response.success, response.message = False, "not configured"
            return response
        with self.lock:
            if self._saver is not None:
                self._saver.join()
            n = len(self.detector.database)
            self.detector.use_database(KeyframeDatabase(self.detector.schema(), index=self.config.database_index))
            self._loop_edges.clear()
            self.autosave_suspended = bool(self.database_path)
        kept = (f"; {self.database_path} on disk is kept and autosave is suspended until ~/save_database"
                if self.database_path else "")
        response.success, response.message = True, f"cleared {n} keyframes from memory{kept}"
        self.log.warning(response.message)
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        self.paused = bool(request.data)
        response.success = True
        response.message = ("paused: scans are received and counted, not matched or added" if self.paused
                            else "resumed: matching and adding scans")
        self.log.info(response.message)
        return response

    # -- worker thread: the heavy part ---------------------------------------------------------------------
    def _work(self) -> None:
        """Process queued scans and autosave; an unexpected error is logged and counted, never the end of the worker."""
        while self._running:
            item = self.scans.get(timeout=0.2)
            try:
                with self.lock:
                    self._apply_pending()
                    if item is not None:
                        self._process(*item)
                    period = self.config.autosave_period_s
                    if period > 0 and time.monotonic() - self._last_save >= period:
                        self._autosave()
            except LprError as exc:
                self._count("errors")
                self.warn("errors", f"{type(exc).__name__}: {exc}")
            except Exception:  # a bug must not silently stop loop detection: say so and go on with the next scan
                self._count("errors")
                self.warn("errors", f"unexpected error while processing a scan:\n{traceback.format_exc()}")

    def _count(self, kind: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self.window.add(kind)

    def _process(self, arrival: float, msg: PointCloud2) -> None:
        t0 = time.monotonic()
        if self.inputs.camera is not None:  # newer scans wait in the queue: keep their images, drop older ones
            self.inputs.camera.hold_from(stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec))
        if self.paused:
            self._count("paused")
            return
        try:
            scan = pointcloud2_to_scan(msg)
        except MessageFormatError as exc:
            self._count("malformed")
            self.warn("malformed", f"skipping malformed PointCloud2: {exc}")
            return
        deadline = time.monotonic() + self.settings.sync_wait_s  # the odometry (and image) stamped after the scan
        while self._running and not self.inputs.ready(scan) and time.monotonic() < deadline:
            time.sleep(0.002)
        self.inputs.odometry_absent()
        if self.inputs.odometry_late(scan):  # the end of a stream, or odometry lagging more than sync_wait_s
            self._count("odometry_late")
            self.warn("odometry_late", f"processing scan at {scan.stamp:.3f} s without odometry past the end of its "
                      f"sweep after waiting sync_wait_s {self.settings.sync_wait_s:g} s (its pose comes from older "
                      f"odometry; raise sync_wait_s if the odometry lags)")
        if self.inputs.camera is not None:
            scan.camera, why = self.inputs.camera_frame(scan.stamp_ns)
            if scan.camera is None:
                self._count("no_image")
                self.warn("no_image", f"skipping scan at {scan.stamp:.3f} s: {why}")
                return
        result: ScanResult = self.detector.process(scan, self.inputs.odometry_for(scan.frame_id))
        self._count("processed")
        if result.new_session:
            self._count("sessions")
            self.log.warning(result.new_session)
        if result.rejected:
            self._count("rejected")
            self.warn("rejected", f"rejecting scan at {scan.stamp:.3f} s: {result.rejected}")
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
        end = time.monotonic()
        self.window.add_latency(end - arrival, end - t0)

    def warn(self, kind: str, text: str) -> None:
        """Each distinct problem (its message with the numbers taken out) is logged at most every WARN_PERIOD_S;
        the counts go to /diagnostics."""
        self.last_problem = text
        now = time.monotonic()
        problem = re.sub(r"[\d.]+", "#", text)
        if now - self._last_warn.get(problem, -1e9) >= WARN_PERIOD_S:
            self._last_warn[problem] = now
            self.log.warning(f"{text} ({self.counts.get(kind, 0)} {kind} so far)")

    def _autosave(self) -> None:
        """Start writing a snapshot of the database on a saver thread (detection goes on meanwhile); a save still
        running is left to finish. Only what was added since the last save is written."""
        self._last_save = time.monotonic()
        if not self.database_path or self.autosave_suspended or (self._saver is not None and self._saver.is_alive()):
            return
        database = self.detector.database
        snapshot = database.snapshot()

        def write() -> None:
            try:
                database.write_snapshot(snapshot, self.database_path)
            except LprError as exc:
                self._count("errors")
                self.warn("errors", f"autosave of {self.database_path} failed: {exc}")

        self._saver = threading.Thread(target=write, name="lpr-saver", daemon=True)
        self._saver.start()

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
        msg.header.frame_id = self.settings.map_frame  # the frame the earlier session's poses were stored in
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns_to_stamp(loop.query_stamp_ns)
        p, q = pose
        msg.pose.pose.position.x, msg.pose.pose.position.y, msg.pose.pose.position.z = (float(v) for v in p)
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in q)
        msg.pose.covariance = [float(v) for v in covariance.reshape(36)]
        self.reloc_pub.publish(msg)
        self.counts["relocalizations"] += 1

    def publish_diagnostics(self) -> None:
        """The detector status and the points frequency check (module docstring), on /diagnostics."""
        msg = DiagnosticArray(status=self.diagnostic_statuses())
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    def diagnostic_statuses(self, now: float | None = None) -> list[DiagnosticStatus]:
        now = time.monotonic() if now is None else now
        dropped = self.scans.dropped
        for _ in range(dropped - self._dropped_seen):
            self.window.add("dropped", now)
        self._dropped_seen = dropped
        self.window.prune(now)
        return [self._detector_status(now), self._rate_status(now)]

    def _detector_status(self, now: float) -> DiagnosticStatus:
        s = self.settings
        name = f"{self.node.get_name()}: {DETECTOR_STATUS}"
        in_window = {kind: self.window.count(kind) for kind in (*PROBLEMS, "errors", "received", "processed")}
        since = now - (self._last_arrival if self._last_arrival is not None else self._started)
        problems = {k: in_window[k] for k in PROBLEMS if in_window[k]}
        if since > s.stale_timeout_s:
            level = DiagnosticStatus.STALE
            heard = "no scan received yet" if self._last_arrival is None else "no scan received"
            message = f"{heard} on {self.node.resolve_topic_name('points')} for {since:.1f} s"
        elif in_window["errors"]:
            level = DiagnosticStatus.ERROR
            message = f"{in_window['errors']} errors in the last {s.window_s:g} s: {self.last_problem}"
        elif problems:
            listed = ", ".join(f"{n} {k}" for k, n in problems.items())
            level, message = DiagnosticStatus.WARN, f"{listed} in the last {s.window_s:g} s: {self.last_problem}"
        else:
            level, message = DiagnosticStatus.OK, "paused" if self.paused else "ok"
        latency, worker = self.window.latencies_ms()
        database = self.detector.database if self.detector is not None else None
        c = self.counts
        values: dict[str, Any] = {
            "scans_received": c["received"],
            "scans_processed": c["processed"],
            "scans_dropped_queue_full": self.scans.dropped,
            "scans_malformed": c["malformed"],
            "scans_rejected": c["rejected"],
            "scans_without_image": c["no_image"],
            "scans_paused": c["paused"],
            "scans_odometry_late": c["odometry_late"],  # processed before odometry past their sweep arrived
            "odometry_received": c["odometry"],
            "odometry_malformed": c["odometry_malformed"],
            "errors": c["errors"],
            "keyframes": c["keyframes"],
            "loop_closures": c["loops"],
            "candidates_rejected": c["candidates_rejected"],
            "relocalizations": c["relocalizations"],
            "new_sessions": c["sessions"],
            "database_size": len(database) if database is not None else 0,
            "session": database.session if database is not None else 0,
            "queue_length": len(self.scans),
            "paused": str(self.paused).lower(),
            "autosave_suspended": str(self.autosave_suspended).lower(),
            "window_s": s.window_s,
            **{f"{k}_in_window": v for k, v in in_window.items()},
            "latency_p50_ms": _percentile(latency, 50),  # message arrival -> results published (queue wait included)
            "latency_p99_ms": _percentile(latency, 99),
            "latency_max_ms": round(float(latency.max()), 3) if latency.size else float("nan"),
            "processing_p50_ms": _percentile(worker, 50),  # the worker's own time
            "processing_max_ms": round(float(worker.max()), 3) if worker.size else float("nan"),
            "seconds_since_last_scan": round(since, 3) if self._last_arrival is not None else float("nan"),
        }
        return _status(level, name, message, self.lidar_frame or "unknown", values)

    def _rate_status(self, now: float) -> DiagnosticStatus:
        """diagnostic_updater's FrequencyStatus on the arrivals of `points`."""
        s = self.settings
        events = self.window.count("received")
        duration = min(s.window_s, max(now - self._started, 1e-9))
        rate = events / duration
        low = s.min_rate_hz * (1 - s.rate_tolerance)
        high = s.max_rate_hz * (1 + s.rate_tolerance) if s.max_rate_hz > 0 else float("inf")
        if events == 0:
            level, message = DiagnosticStatus.ERROR, "No events recorded."
        elif rate < low:
            level, message = DiagnosticStatus.WARN, "Frequency too low."
        elif rate > high:
            level, message = DiagnosticStatus.WARN, "Frequency too high."
        else:
            level, message = DiagnosticStatus.OK, "Desired frequency met"
        values = {
            "Events in window": events,
            "Events since startup": self.counts["received"],
            "Duration of window (s)": round(duration, 6),
            "Actual frequency (Hz)": round(rate, 6),
            "Minimum acceptable frequency (Hz)": s.min_rate_hz,
            "Maximum acceptable frequency (Hz)": s.max_rate_hz if s.max_rate_hz > 0 else "inf",
            "Tolerance": s.rate_tolerance,
        }
        return _status(level, f"{self.node.get_name()}: {RATE_STATUS}", message, self.lidar_frame or "unknown", values)


def _status(level: bytes, name: str, message: str, hardware_id: str, values: dict[str, Any]) -> DiagnosticStatus:
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    return status


def run_node(make_node: Callable[[], Node], executable: str, argv: list[str] | None = None) -> int:
    """A node's main: rclpy.init, make_node(), spin on a multi-threaded executor (the services' callback group
    beside the subscriptions) until SIGINT or SIGTERM (or the node's `finalized`), then node.finish() (stop, save)
    and tear down. The signals are the node's own (rclpy's handlers are off), so the context stays valid while it
    saves and a second Ctrl-C during the save is only logged. Exit code 0, 1 when the save failed, 2 on bad
    parameters or an unusable database."""
    import sys

    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=argv if argv is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    node: Node | None = None

    def on_signal(signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        if stop.is_set():
            message = f"{name} while stopping: finishing the save first"
            if node is not None:
                node.get_logger().warning(message)
            else:
                print(message, file=sys.stderr)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)  # kept to the end: a late Ctrl-C is only logged, never a traceback
    try:
        try:
            node = make_node()
        except LprError as exc:
            print(f"{executable}: error: {exc}", file=sys.stderr)
            return 2
        executor = MultiThreadedExecutor(num_threads=2)
        executor.add_node(node)
        try:
            while not stop.is_set() and rclpy.ok() and not getattr(node, "finalized", False):
                try:
                    executor.spin_once(timeout_sec=0.1)
                except ExternalShutdownException:
                    break
                except Exception:  # a failing callback (or rclpy refusing a request) must not end loop detection
                    node.get_logger().error(f"a callback failed:\n{traceback.format_exc()}")
            saved = node.finish()
        finally:
            executor.shutdown()
            destroyed, node = node, None
            destroyed.destroy_node()
        return 0 if saved else 1
    finally:
        rclpy.try_shutdown()
        for sig in (signal.SIGINT, signal.SIGTERM):  # saved and shut down: a late signal must not kill the exit
            signal.signal(sig, signal.SIG_IGN)  # (Python's finalization resets its own handlers to SIG_DFL, not SIG_IGN)
