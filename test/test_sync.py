"""When a scan is ready (lpr_core.sync): the rule the node and `lpr replay` share, so both give a scan the same pose
and image whatever order the messages come in."""

from __future__ import annotations

import numpy as np

from lpr_core.config import load_detector_config
from lpr_core.scan import Scan
from lpr_core.sync import SensorInputs

S = 1_000_000_000


def scan_at(stamp_ns: int, sweep_s: float = 0.1) -> Scan:
    return Scan(points=np.zeros((3, 3), np.float32), stamp_ns=stamp_ns, time=np.array([0.0, sweep_s / 2, sweep_s], np.float32))


def test_the_first_scan_waits_for_the_first_odometry_and_then_for_its_sweep_end() -> None:
    inputs = SensorInputs(load_detector_config(), needs_camera=False)
    scan = scan_at(10 * S)
    assert not inputs.ready(scan)  # a bag's first scan usually comes just before its first odometry
    inputs.add_odometry(10 * S, np.eye(4), "odom", "base_link")
    assert not inputs.ready(scan)  # ... and its sweep ends 0.1 s later: the next odometry brackets it
    inputs.add_odometry(10 * S + S // 5, np.eye(4), "odom", "base_link")
    assert inputs.ready(scan)


def test_without_odometry_only_the_first_scan_waits() -> None:
    inputs = SensorInputs(load_detector_config(), needs_camera=False)
    assert not inputs.ready(scan_at(10 * S))
    inputs.odometry_absent()  # the first scan waited sync_wait_s in vain
    assert inputs.ready(scan_at(10 * S)) and inputs.ready(scan_at(11 * S))
    inputs.add_odometry(12 * S, np.eye(4), "odom", "base_link")  # odometry that starts late is waited for again
    assert not inputs.ready(scan_at(13 * S))


def test_odometry_absent_after_odometry_arrived_changes_nothing() -> None:
    inputs = SensorInputs(load_detector_config(), needs_camera=False)
    inputs.add_odometry(10 * S, np.eye(4), "odom", "base_link")
    inputs.odometry_absent()
    assert not inputs.ready(scan_at(11 * S))


def test_a_camera_scan_waits_for_the_intrinsics_and_an_image_at_or_after_it() -> None:
    config = load_detector_config(model="mmdf", overrides={"checkpoint": "none", "camera_extrinsic": [0, 0, 0, 0, 0, 0]})
    inputs = SensorInputs(config, needs_camera=True)
    inputs.odometry_absent()
    scan = scan_at(10 * S, sweep_s=0.0)
    image = np.zeros((4, 6, 3), np.uint8)
    inputs.add_image(10 * S - S // 100, image)
    assert not inputs.ready(scan)  # an image before the scan: a nearer one may still come
    inputs.add_image(10 * S, image)
    assert not inputs.ready(scan)  # the image has come, camera_info not yet (a bag writes it after the image)
    inputs.add_intrinsics(np.eye(3), np.zeros(5))
    assert inputs.ready(scan)
    frame, why = inputs.camera_frame(scan.stamp_ns)
    assert frame is not None and frame.stamp_ns == 10 * S, why
