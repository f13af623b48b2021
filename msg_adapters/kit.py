"""Message construction for either ROS Python binding.

Decoding is duck-typed (rclpy and rosbags messages expose the same field names). Encoding needs the
binding's message classes and its storage for uint8[] / float64[] fields: a MessageKit carries both.
`rosbags_kit()` is defined here; the rclpy kit lives in `lpr_ros.messages` so this package never imports rclpy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class MessageKit:
    """new(type_name, **fields) builds a message, e.g. new('sensor_msgs/msg/PointField', name='x', ...).

    uint8_array(buf) turns bytes into the binding's uint8[] value (rclpy: array.array('B'); rosbags: ndarray).
    """

    new: Callable[..., Any]
    uint8_array: Callable[[bytes], Any]
    float64_array: Callable[[np.ndarray], Any]

    def time(self, stamp_ns: int) -> Any:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return self.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        return self.new("std_msgs/msg/Header", stamp=self.time(stamp_ns), frame_id=frame_id)


def rosbags_kit(store: str = "ros2_jazzy") -> MessageKit:
    """A MessageKit building rosbags dataclass messages of the given typestore (ROS 2 Jazzy by default)."""
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores(store))

    def new(type_name: str, **fields: Any) -> Any:
        return typestore.types[type_name](**fields)

    return MessageKit(
        new=new,
        uint8_array=lambda buf: np.frombuffer(buf, dtype=np.uint8).copy(),
        float64_array=lambda values: np.asarray(values, dtype=np.float64).copy(),
    )
