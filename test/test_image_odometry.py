"""Image / CameraInfo / Odometry <-> numpy on real rclpy and rosbags messages, with a real KITTI image and trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image as PilImage
from scipy.spatial.transform import Rotation

from lpr_core.errors import MessageFormatError
from lpr_core.geometry import yaw_pose
from lpr_core.io.readers import read_kitti_calib, read_kitti_poses
from lpr_ros.messages import rclpy_kit
from msg_adapters.image import (
    CameraIntrinsics,
    camera_info_to_intrinsics,
    image_to_rgb,
    intrinsics_to_camera_info,
    rgb_to_image,
)
from msg_adapters.kit import MessageKit, rosbags_kit
from msg_adapters.odometry import odometry_to_pose, pose_to_odometry

STAMP_NS = 1_317_000_000_500_000_001


@pytest.fixture(params=["rclpy", "rosbags"])
def kit(request: pytest.FixtureRequest) -> MessageKit:
    return rclpy_kit() if request.param == "rclpy" else rosbags_kit()


@pytest.fixture
def kitti_rgb(real_data: Path) -> np.ndarray:
    return np.asarray(PilImage.open(real_data / "kitti_object" / "image_2" / "000000.png").convert("RGB"))


def image_msg(kit: MessageKit, encoding: str, height: int, width: int, step: int, data: bytes, is_bigendian: int = 0) -> object:
    return kit.new("sensor_msgs/msg/Image", header=kit.header(STAMP_NS, "cam"), height=height, width=width,
                   encoding=encoding, is_bigendian=is_bigendian, step=step, data=kit.uint8_array(data))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_image_round_trips(encoding: str, kit: MessageKit, kitti_rgb: np.ndarray) -> None:
    msg = rgb_to_image(kitti_rgb, kit, STAMP_NS, "cam", encoding=encoding)
    assert (msg.height, msg.width, msg.encoding, msg.header.frame_id) == (*kitti_rgb.shape[:2], encoding, "cam")
    rgb = image_to_rgb(msg)
    assert rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, kitti_rgb)


def test_channel_order_of_bgr_and_bgra_bytes(kit: MessageKit) -> None:
    pixel = np.array([[[10, 20, 30]]], dtype=np.uint8)
    assert bytes(rgb_to_image(pixel, kit, 0, "cam", "bgr8").data) == bytes([30, 20, 10])
    assert bytes(rgb_to_image(pixel, kit, 0, "cam", "bgra8").data) == bytes([30, 20, 10, 255])
    assert image_to_rgb(image_msg(kit, "bgra8", 1, 1, 4, bytes([30, 20, 10, 0]))).tolist() == [[[10, 20, 30]]]


def test_mono_images_decode_to_grey_rgb(kit: MessageKit, kitti_rgb: np.ndarray) -> None:
    r, g, b = (kitti_rgb[..., i].astype(np.int64) for i in range(3))
    luma = ((299 * r + 587 * g + 114 * b + 500) // 1000).astype(np.uint8)  # BT.601, rounded to nearest
    for encoding in ("mono8", "mono16"):
        rgb = image_to_rgb(rgb_to_image(kitti_rgb, kit, STAMP_NS, "cam", encoding=encoding))
        for channel in range(3):
            np.testing.assert_array_equal(rgb[..., channel], luma)


def test_row_padding_in_step_is_skipped(kit: MessageKit, kitti_rgb: np.ndarray) -> None:
    crop = kitti_rgb[:50, :77]
    padded = np.pad(crop.reshape(50, 77 * 3), ((0, 0), (0, 9)), constant_values=0xAB)
    rgb = image_to_rgb(image_msg(kit, "rgb8", 50, 77, 77 * 3 + 9, padded.tobytes()))
    np.testing.assert_array_equal(rgb, crop)


@pytest.mark.parametrize("is_bigendian", [0, 1])
def test_mono16_honours_byte_order_and_scales_to_8_bit(is_bigendian: int, kit: MessageKit) -> None:
    values = np.array([[0, 0x1234, 0xFFFF], [0x0100, 0x80FF, 257 * 7]])
    data = values.astype(">u2" if is_bigendian else "<u2").tobytes()
    rgb = image_to_rgb(image_msg(kit, "mono16", 2, 3, 6, data, is_bigendian=is_bigendian))
    np.testing.assert_array_equal(rgb[..., 0], [[0, 0x12, 0xFF], [0x01, 0x80, 7]])


IMAGE_PROBLEMS = {
    "unsupported encoding": (dict(encoding="yuv422"), r"unsupported image encoding 'yuv422'"),
    "float encoding": (dict(encoding="32FC1"), r"unsupported image encoding '32FC1'"),
    "data too short": (dict(data=bytes(4 * 3 * 2 - 1)), r"image data has 23 bytes, fewer than step x height = 12 x 2"),
    "step smaller than a row": (dict(step=11, data=bytes(22)), r"image step 11 is smaller than width x bytes per pixel = 4 x 3"),
}


@pytest.mark.parametrize("case", IMAGE_PROBLEMS)
def test_malformed_image_raises_message_format_error(case: str, kit: MessageKit) -> None:
    changes, message = IMAGE_PROBLEMS[case]
    fields = dict(encoding="rgb8", height=2, width=4, step=12, data=bytes(24)) | changes
    with pytest.raises(MessageFormatError, match=message):
        image_to_rgb(image_msg(kit, **fields))


def test_rgb_to_image_refuses_non_rgb_arrays(kit: MessageKit) -> None:
    with pytest.raises(MessageFormatError, match="H x W x 3 uint8"):
        rgb_to_image(np.zeros((4, 4), dtype=np.uint8), kit, 0, "cam")
    with pytest.raises(MessageFormatError, match="unsupported image encoding 'rgb16'"):
        rgb_to_image(np.zeros((4, 4, 3), dtype=np.uint8), kit, 0, "cam", encoding="rgb16")


def test_kitti_camera_info_round_trips(kit: MessageKit, real_data: Path, kitti_rgb: np.ndarray) -> None:
    P2 = read_kitti_calib(real_data / "kitti_object" / "calib" / "000000.txt")["P2"]
    height, width = kitti_rgb.shape[:2]
    intrinsics = CameraIntrinsics(K=P2[:, :3], D=np.array([-0.3, 0.1, 0.001, -0.002, 0.0]), width=width, height=height)

    msg = intrinsics_to_camera_info(intrinsics, kit, STAMP_NS, "camera_2")
    np.testing.assert_array_equal(np.asarray(msg.p).reshape(3, 4), np.hstack([P2[:, :3], np.zeros((3, 1))]))
    np.testing.assert_array_equal(np.asarray(msg.r), np.eye(3).reshape(-1))
    back = camera_info_to_intrinsics(msg)

    np.testing.assert_array_equal(back.K, P2[:, :3])
    np.testing.assert_array_equal(back.D, intrinsics.D)
    assert (back.width, back.height, back.distortion_model) == (width, height, "plumb_bob")


def test_uncalibrated_camera_info_raises(kit: MessageKit) -> None:
    msg = intrinsics_to_camera_info(CameraIntrinsics(K=np.zeros((3, 3)), D=np.zeros(0), width=640, height=480), kit, 0, "cam")
    with pytest.raises(MessageFormatError, match="uncalibrated camera"):
        camera_info_to_intrinsics(msg)
    sizeless = CameraIntrinsics(K=np.diag([500.0, 500.0, 1.0]), D=np.zeros(5), width=0, height=0)
    msg = intrinsics_to_camera_info(sizeless, kit, 0, "cam")
    with pytest.raises(MessageFormatError, match="image size is 0 x 0"):
        camera_info_to_intrinsics(msg)


def test_kitti_trajectory_round_trips_through_odometry(kit: MessageKit, real_data: Path) -> None:
    poses = read_kitti_poses(real_data / "kitti_odometry" / "sequences" / "00" / "poses.txt")[::97]
    for i, pose in enumerate(poses):
        msg = pose_to_odometry(pose, kit, STAMP_NS + i, twist_linear=(1.0, 2.0, 3.0), twist_angular=(0.0, 0.0, 0.5))
        assert (msg.header.frame_id, msg.child_frame_id, msg.twist.twist.linear.y, msg.twist.twist.angular.z) == (
            "odom", "base_link", 2.0, 0.5)
        stamp_ns, back = odometry_to_pose(msg)
        assert stamp_ns == STAMP_NS + i
        # KITTI rotations are rounded to 6 digits, so this tolerance is the file's, not the conversion's
        np.testing.assert_allclose(back, pose, atol=1e-5)


def test_pose_round_trips_to_machine_precision_and_quaternion_is_xyzw(kit: MessageKit) -> None:
    pose = yaw_pose(3.0, -4.0, 0.5, np.pi / 2)
    msg = pose_to_odometry(pose, kit, STAMP_NS, frame_id="map", child_frame_id="lidar")
    q = msg.pose.pose.orientation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)
    assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == (3.0, -4.0)
    for rotation in Rotation.random(20, random_state=0):
        pose[:3, :3] = rotation.as_matrix()
        np.testing.assert_allclose(odometry_to_pose(pose_to_odometry(pose, kit, 0))[1], pose, atol=1e-12)


def test_unnormalised_quaternion_is_normalised_and_a_zero_one_raises(kit: MessageKit) -> None:
    msg = pose_to_odometry(yaw_pose(1.0, 2.0, 3.0, 0.3), kit, STAMP_NS)
    q = msg.pose.pose.orientation
    q.x, q.y, q.z, q.w = 2 * q.x, 2 * q.y, 2 * q.z, 2 * q.w
    np.testing.assert_allclose(odometry_to_pose(msg)[1], yaw_pose(1.0, 2.0, 3.0, 0.3), atol=1e-12)
    q.x = q.y = q.z = q.w = 0.0
    with pytest.raises(MessageFormatError, match="not a rigid transform"):
        odometry_to_pose(msg)


def test_pose_that_is_not_rigid_is_refused(kit: MessageKit) -> None:
    with pytest.raises(MessageFormatError, match="not a rotation"):
        pose_to_odometry(np.diag([2.0, 1.0, 1.0, 1.0]), kit, 0)
    with pytest.raises(MessageFormatError, match="4x4"):
        pose_to_odometry(np.eye(3), kit, 0)


def test_a_lagging_scan_still_pairs_with_its_own_image_and_old_images_go() -> None:
    from lpr_core.camera import CameraPairing

    pairing = CameraPairing([0, 0, 0, 0, 0, 0], slop_s=0.05, maxlen=5)
    pairing.add_intrinsics(np.eye(3), np.zeros(5))
    pairing.hold_from(1_000_000_000)  # the worker is on the scan at 1.0 s; scans after it are queued
    image = np.zeros((4, 6, 3), np.uint8)
    for i in range(40):  # the camera runs 4 s ahead of the worker
        pairing.add_image(1_000_000_000 + i * 100_000_000, image + i)
    frame, why = pairing.frame_for(1_200_000_000)
    assert frame is not None and frame.stamp_ns == 1_200_000_000 and frame.image[0, 0, 0] == 2, why
    pairing.hold_from(4_000_000_000)  # the worker caught up: images older than its scan (less the slop) go
    assert pairing.frame_for(1_200_000_000)[0] is None
    assert pairing.frame_for(4_000_000_000)[0].stamp_ns == 4_000_000_000
    for i in range(40, 60):
        pairing.add_image(1_000_000_000 + i * 100_000_000, image)
    assert len(pairing._stamps) == 30  # from 4.0 s on: what queued scans may still pair with


def test_images_are_not_kept_beyond_max_bytes() -> None:
    from lpr_core.camera import CameraPairing

    image = np.zeros((100, 100, 3), np.uint8)
    pairing = CameraPairing([0, 0, 0, 0, 0, 0], slop_s=0.05, maxlen=5, max_bytes=20 * image.nbytes)
    pairing.hold_from(0)
    for i in range(100):
        pairing.add_image(i * 100_000_000, image)
    assert len(pairing._stamps) == 20
