"""Driving the live node from Python: loop_closure_node (or loop_closure_lifecycle_node) in a subprocess, and an
rclpy client that publishes scans (or plays a bag), collects what the node publishes and calls its services,
parameters and lifecycle transitions, over real DDS. Used by `make demo`, the tests and the benchmarks.

Both sides load config/fastdds_large_data.xml (FASTRTPS_DEFAULT_PROFILES_FILE) unless the environment names
another profile, so large clouds arrive whole (see that file)."""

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

PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"  # what Fast DDS 2.14 (ROS 2 Jazzy) reads
EXECUTABLES = {"loop_closure_node": "lpr_ros.node", "loop_closure_lifecycle_node": "lpr_ros.lifecycle_node"}


def large_data_profile() -> Path:
    """config/fastdds_large_data.xml of this checkout or install."""
    from lpr_core.resources import config_dir

    return config_dir() / "fastdds_large_data.xml"


def transport_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """env (default os.environ) with the large-data Fast DDS profile unless it names a profile already
    (LPR_DDS_PROFILE=default: none, Fast DDS's own transports)."""
    env = dict(os.environ if env is None else env)
    if env.get("LPR_DDS_PROFILE") == "default":
        env.pop(PROFILE_ENV, None)
    elif not env.get(PROFILE_ENV):
        env[PROFILE_ENV] = str(large_data_profile())
    return env


def use_transport_profile() -> None:
    """Load the large-data profile into this process's DDS participants (before its first rclpy.init)."""
    wanted = transport_env()
    if PROFILE_ENV in wanted:
        os.environ[PROFILE_ENV] = wanted[PROFILE_ENV]
    else:
        os.environ.pop(PROFILE_ENV, None)


def node_command(executable: str = "loop_closure_node") -> list[str]:
    """The installed console script, as users run it (`make` installs it into .venv/bin)."""
    script = Path(sys.executable).parent / executable
    return [str(script)] if script.is_file() else [sys.executable, "-m", EXECUTABLES[executable]]


class NodeProcess:
    """`loop_closure_node --ros-args ...` as a user runs it; output captured to a log file."""

    def __init__(self, ros_args: list[str], log_path: Path, executable: str = "loop_closure_node") -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        command = [*node_command(executable), "--ros-args", *ros_args]
        env = {**transport_env(), "PYTHONUNBUFFERED": "1", "RCUTILS_COLORIZED_OUTPUT": "0"}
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


def run_node_to_exit(ros_args: list[str], timeout: float = 60.0,
                     executable: str = "loop_closure_node") -> subprocess.CompletedProcess:
    """Run the node until it exits by itself (e.g. on bad parameters), capturing its output."""
    command = [*node_command(executable), "--ros-args", *ros_args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=transport_env())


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

        use_transport_profile()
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

    def latest_diagnostics(self, status_name: str = "loop closure detector") -> dict[str, str]:
        """The newest /diagnostics status whose name ends with status_name, as its values plus `message`, `level`
        (an int as text) and `hardware_id`; {} before one arrived."""
        with self._lock:
            for array in reversed(self.diagnostics):
                for status in array.status:
                    if status.name.endswith(status_name):
                        level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
                        return {kv.key: kv.value for kv in status.values} | {
                            "message": status.message, "level": str(level), "hardware_id": status.hardware_id}
        return {}

    def wait_until(self, predicate: Callable[[dict[str, str]], bool], timeout: float = 60.0,
                   status_name: str = "loop closure detector") -> dict[str, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            diag = self.latest_diagnostics(status_name)
            if diag and predicate(diag):
                return diag
            time.sleep(0.1)
        return self.latest_diagnostics(status_name)

    def call(self, service_type: type, name: str, request: Any | None = None, timeout: float = 30.0) -> Any:
        """Call a service (e.g. std_srvs/Trigger on /loop_closure_node/save_database) and return its response;
        TimeoutError when it is not offered or does not answer within timeout."""
        client = self.node.create_client(service_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {name} is not offered")
            future = client.call_async(request if request is not None else service_type.Request())
            deadline = time.monotonic() + timeout
            while not future.done() and time.monotonic() < deadline:
                time.sleep(0.02)
            if not future.done():
                raise TimeoutError(f"service {name} did not answer within {timeout} s")
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, node_name: str, values: dict[str, Any], timeout: float = 30.0) -> list[Any]:
        """`ros2 param set` for each value (one request, applied one by one): the SetParametersResult of each."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return list(self.call(SetParameters, f"{node_name}/set_parameters", request, timeout).results)

    def get_parameters(self, node_name: str, names: list[str], timeout: float = 30.0) -> dict[str, Any]:
        """`ros2 param get`: name -> value (Python)."""
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import Parameter

        response = self.call(GetParameters, f"{node_name}/get_parameters", GetParameters.Request(names=names), timeout)
        values = zip(names, response.values, strict=True)
        return {n: Parameter.from_parameter_msg(ParameterMsg(name=n, value=v)).value for n, v in values}

    def describe_parameters(self, node_name: str, names: list[str], timeout: float = 30.0) -> dict[str, Any]:
        """`ros2 param describe`: name -> rcl_interfaces/ParameterDescriptor."""
        from rcl_interfaces.srv import DescribeParameters

        response = self.call(DescribeParameters, f"{node_name}/describe_parameters", DescribeParameters.Request(names=names),
                             timeout)
        return dict(zip(names, response.descriptors, strict=True))

    def lifecycle(self, node_name: str, transition: str, timeout: float = 120.0) -> bool:
        """`ros2 lifecycle set NODE configure|activate|deactivate|cleanup|shutdown`: whether the transition succeeded."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        ids = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP}
        if transition == "shutdown":  # one shutdown transition per primary state, as `ros2 lifecycle set` picks
            shutdown = {"unconfigured": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
                        "inactive": Transition.TRANSITION_INACTIVE_SHUTDOWN, "active": Transition.TRANSITION_ACTIVE_SHUTDOWN}
            ids["shutdown"] = shutdown[self.lifecycle_state(node_name, timeout)]
        request = ChangeState.Request(transition=Transition(id=ids[transition]))
        return bool(self.call(ChangeState, f"{node_name}/change_state", request, timeout).success)

    def lifecycle_state(self, node_name: str, timeout: float = 30.0) -> str:
        """`ros2 lifecycle get NODE`: the state's label (unconfigured, inactive, active, finalized)."""
        from lifecycle_msgs.srv import GetState

        return str(self.call(GetState, f"{node_name}/get_state", GetState.Request(), timeout).current_state.label)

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
