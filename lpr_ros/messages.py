"""The rclpy MessageKit: msg_adapters encoders building rclpy messages."""

from __future__ import annotations

import array
import importlib
from functools import cache
from typing import Any

import numpy as np

from msg_adapters.kit import MessageKit


@cache
def message_class(type_name: str) -> type:
    """The rclpy message class of 'package/msg/Name'."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def _new(type_name: str, **fields: Any) -> Any:
    return message_class(type_name)(**fields)


def rclpy_kit() -> MessageKit:
    """A MessageKit building rclpy (rosidl-generated) messages."""
    return MessageKit(
        new=_new,
        uint8_array=lambda buf: array.array("B", buf),
        float64_array=lambda values: array.array("d", np.asarray(values, dtype=np.float64).tobytes()),
    )
