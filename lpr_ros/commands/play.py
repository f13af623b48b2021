"""`lpr play BAG [--rate R] [--topics T ...]`: publish a bag over DDS, for machines without `ros2 bag play`."""

from __future__ import annotations

import argparse

HELP = "publish a bag's messages over DDS at the recorded pace (like `ros2 bag play`)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="bag directory (or .db3 / .mcap file)")
    parser.add_argument("--rate", type=float, default=1.0, help="speed factor (0: as fast as possible)")
    parser.add_argument("--topics", nargs="+", help="only these topics")
    parser.add_argument("--wait-for-subscriber", metavar="TOPIC", help="wait until TOPIC has a subscriber before playing")


def run(args: argparse.Namespace) -> int:
    import time

    import rclpy

    from lpr_ros.player import play_bag

    rclpy.init()
    node = rclpy.create_node("lpr_play")
    try:
        if args.wait_for_subscriber:
            while node.count_subscribers(args.wait_for_subscriber) == 0:
                time.sleep(0.1)
        count = play_bag(node, args.bag, rate=args.rate, topics=args.topics)
        print(f"published {count} messages from {args.bag}")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
