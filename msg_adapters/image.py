"""sensor_msgs/Image <-> H x W x 3 uint8 RGB, and sensor_msgs/CameraInfo <-> CameraIntrinsics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lpr_core.errors import MessageFormatError
from msg_adapters.kit import MessageKit

# encoding -> (bytes per channel, channels, which channel holds R, G, B)
ENCODINGS: dict[str, tuple[int, int, tuple[int, int, int]]] = {
    "rgb8": (1, 3, (0, 1, 2)),
    "bgr8": (1, 3, (2, 1, 0)),
    "rgba8": (1, 4, (0, 1, 2)),
    "bgra8": (1, 4, (2, 1, 0)),
    "mono8": (1, 1, (0, 0, 0)),
    "mono16": (2, 1, (0, 0, 0)),
}
LUMA_PER_MILLE = np.array([299, 587, 114], dtype=np.uint32)  # ITU-R BT.601 RGB -> mono, in integers (no rounding ties)
MONO16_PER_MONO8 = 257  # 255 * 257 = 65535: 8 <-> 16 bit scaling that round-trips exactly (v >> 8 inverts it)


@dataclass
class CameraIntrinsics:
    """What CameraInfo says about a camera: K 3x3, distortion D (n,), image size, distortion model."""

    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    distortion_model: str = "plumb_bob"


def image_to_rgb(msg: Any) -> np.ndarray:
    """Image (rclpy or rosbags) -> H x W x 3 uint8 RGB; honours step row padding and is_bigendian (mono16 scaled to 8 bit)."""
    if msg.encoding not in ENCODINGS:
        raise MessageFormatError(f"unsupported image encoding {msg.encoding!r}; supported: {', '.join(ENCODINGS)}")
    depth, channels, rgb_channels = ENCODINGS[msg.encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * depth
    if step < row_bytes:
        raise MessageFormatError(f"image step {step} is smaller than width x bytes per pixel = {width} x {channels * depth}")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size < step * height:
        raise MessageFormatError(f"image data has {data.size} bytes, fewer than step x height = {step} x {height}")
    rows = np.ascontiguousarray(data[: step * height].reshape(height, step)[:, :row_bytes])
    if depth == 2:
        rows = (rows.view(">u2" if msg.is_bigendian else "<u2") >> 8).astype(np.uint8)
    return rows.reshape(height, width, channels)[..., list(rgb_channels)]


def rgb_to_image(rgb: np.ndarray, kit: MessageKit, stamp_ns: int, frame_id: str, encoding: str = "rgb8") -> Any:
    """H x W x 3 uint8 RGB -> Image in the given encoding (little-endian, no row padding; alpha 255, mono by BT.601 luma)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise MessageFormatError(f"expected an H x W x 3 uint8 RGB image, got shape {rgb.shape} and dtype {rgb.dtype}")
    if encoding not in ENCODINGS:
        raise MessageFormatError(f"unsupported image encoding {encoding!r}; supported: {', '.join(ENCODINGS)}")
    depth, channels, rgb_channels = ENCODINGS[encoding]
    height, width = rgb.shape[:2]
    if channels == 1:
        gray = ((rgb.astype(np.uint32) @ LUMA_PER_MILLE + 500) // 1000).astype(np.uint8)
        pixels = gray.astype("<u2") * MONO16_PER_MONO8 if depth == 2 else gray
    else:
        pixels = np.full((height, width, channels), 255, dtype=np.uint8)
        pixels[..., list(rgb_channels)] = rgb
    return kit.new(
        "sensor_msgs/msg/Image", header=kit.header(stamp_ns, frame_id), height=height, width=width, encoding=encoding,
        is_bigendian=0, step=width * channels * depth, data=kit.uint8_array(np.ascontiguousarray(pixels).tobytes()),
    )


def camera_info_to_intrinsics(msg: Any) -> CameraIntrinsics:
    """CameraInfo -> CameraIntrinsics; an uncalibrated camera (K zero) or a zero image size raises MessageFormatError."""
    K = np.asarray(msg.k, dtype=np.float64)
    if K.size != 9:
        raise MessageFormatError(f"CameraInfo k has {K.size} values, not 9")
    K = K.reshape(3, 3).copy()
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise MessageFormatError(f"CameraInfo k has no positive focal lengths (fx={K[0, 0]}, fy={K[1, 1]}): uncalibrated camera")
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise MessageFormatError(f"CameraInfo image size is {msg.width} x {msg.height}")
    D = np.asarray(msg.d, dtype=np.float64).copy()
    return CameraIntrinsics(K=K, D=D, width=int(msg.width), height=int(msg.height), distortion_model=str(msg.distortion_model))


def intrinsics_to_camera_info(intr: CameraIntrinsics, kit: MessageKit, stamp_ns: int, frame_id: str) -> Any:
    """CameraIntrinsics -> CameraInfo (R identity, P = [K | 0], no binning, full-image ROI)."""
    K = np.asarray(intr.K, dtype=np.float64).reshape(3, 3)
    P = np.hstack([K, np.zeros((3, 1))])
    roi = kit.new("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return kit.new(
        "sensor_msgs/msg/CameraInfo", header=kit.header(stamp_ns, frame_id), height=int(intr.height), width=int(intr.width),
        distortion_model=intr.distortion_model, d=kit.float64_array(np.asarray(intr.D, dtype=np.float64)),
        k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi,
    )
