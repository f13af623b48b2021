"""Driving the live node from Python: loop_closure_node in a subprocess, and an rclpy client that publishes scans
(or plays a bag) and collects what the node publishes, over real DDS. Used by `make demo` and the tests."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def node_command() -> list[str]:
    """The installed console script, as users run it (`make` installs it into .venv/bin)."""
    script = Path(sys.executable).parent / "loop_closure_node"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "lpr_ros.node"]


class NodeProcess:
    """`loop_closure_node --ros-args ...` as a user runs it; output captured to a log file."""

    def __init__(self, ros_args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        command = [*node_command(), "--ros-args", *ros_args]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "RCUTILS_COLORIZED_OUTPUT": "0"}
        self.proc = subprocess.Popen(command, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def wait_for_output(self, text: str, timeout: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.proc.poll() is not None:
                return text in self.output()
            time.sleep(0.1)
        return False

    def stop(self, sig: int = signal.SIGINT, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")


def run_node_to_exit(ros_args: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run the node until it exits by itself (e.g. on bad parameters), capturing its output."""
    command = [*node_command(), "--ros-args", *ros_args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout)


class RosClient:
    """An rclpy node in the test process: publishes `points` (and `odom`, `image`, `camera_info`), records
    `loop_closures`, `loop_closure_edges` and `/diagnostics`, spinning on a background thread."""

    def __init__(self, points_topic: str = "points", node_name: str = "lpr_client") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2
        from std_msgs.msg import Float64MultiArray

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context)
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.points_pub = self.node.create_publisher(PointCloud2, points_topic, reliable)
        self.odom_pub = self.node.create_publisher(Odometry, "odom", reliable)
        self.image_pub = self.node.create_publisher(Image, "image", reliable)
        self.camera_info_pub = self.node.create_publisher(CameraInfo, "camera_info", reliable)
        self.loops: list[Any] = []
        self.edges: list[Any] = []
        self.diagnostics: list[Any] = []
        self._lock = threading.Lock()
        self.node.create_subscription(Float64MultiArray, "loop_closures", self._record(self.loops), reliable)
        self.node.create_subscription(Float64MultiArray, "loop_closure_edges", self._record(self.edges), reliable)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._record(self.diagnostics), 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def _record(self, sink: list[Any]) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            with self._lock:
                sink.append(msg)

        return callback

    def wait_for_subscriber(self, timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.points_pub.get_subscription_count() > 0:
                return True
            time.sleep(0.05)
        return False

    def latest_diagnostics(self) -> dict[str, str]:
        with self._lock:
            if not self.diagnostics:
                return {}
            status = self.diagnostics[-1].status[0]
            level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
            return {kv.key: kv.value for kv in status.values} | {"message": status.message, "level": str(level)}

    def wait_until(self, predicate: Callable[[dict[str, str]], bool], timeout: float = 60.0) -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            diag = self.latest_diagnostics()
            if diag and predicate(diag):
                return diag
            time.sleep(0.1)
        return self.latest_diagnostics()

    def loop_rows(self) -> list[tuple[float, ...]]:
        """The `loop_closures` messages' values (LIO-SAM's two)."""
        with self._lock:
            return [tuple(m.data) for m in self.loops]

    def loop_edges(self) -> list[Any]:
        """The `loop_closure_edges` messages, decoded (lpr_core.loops.LoopCandidate)."""
        from msg_adapters.loops import loop_edge_from_message

        with self._lock:
            return [loop_edge_from_message(m) for m in self.edges]

    def wait_for_loops(self, count: int, timeout: float = 10.0) -> list[Any]:
        """The decoded edges once `count` arrived (or what arrived by the timeout)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.edges) >= count and len(self.loops) >= count:
                    break
            time.sleep(0.05)
        return self.loop_edges()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=5)
