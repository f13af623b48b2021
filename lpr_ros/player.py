"""`lpr play`: publish a bag's messages over DDS at their recorded pace (this machine has no `ros2 bag play`).

The stored CDR bytes are handed to rclpy as they are (rclpy.serialization.deserialize_message), so the live node
receives exactly what was recorded.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from lpr_core.io.bags import open_bag
from lpr_ros.messages import message_class


def play_bag(node: Node, bag: str | Path, rate: float = 1.0, topics: list[str] | None = None,
             on_message: Callable[[str, int], None] | None = None, match_timeout_s: float = 5.0) -> int:
    """Publish the bag's messages (all topics, or `topics`) from `node`, paced by their recording times divided
    by `rate` (0: as fast as possible). Before the first message, wait up to match_timeout_s for every topic's
    publisher to match a subscriber (DDS discovery of new publishers takes a moment: messages published before
    it completes are lost). Returns how many messages were published."""
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    with open_bag(bag) as reader:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        publishers = {c.topic: (node.create_publisher(message_class(c.msgtype), c.topic, reliable), message_class(c.msgtype))
                      for c in connections}
        deadline = time.monotonic() + match_timeout_s
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p, _ in publishers.values()):
            time.sleep(0.02)
        start_wall = time.monotonic()
        start_bag: int | None = None
        count = 0
        for connection, timestamp, raw in reader.messages(connections=connections):
            start_bag = timestamp if start_bag is None else start_bag
            if rate > 0:
                delay = (timestamp - start_bag) * 1e-9 / rate - (time.monotonic() - start_wall)
                if delay > 0:
                    time.sleep(delay)
            publisher, msg_type = publishers[connection.topic]
            publisher.publish(deserialize_message(raw, msg_type))
            count += 1
            if on_message is not None:
                on_message(connection.topic, timestamp)
        return count
