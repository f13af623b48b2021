"""`lpr descriptors INPUT... --model NAME [--checkpoint FILE] --out FILE.npy`: global descriptors of scans.

INPUT: KITTI .bin files, .pcd files, folders of them, or a ROS 2 bag. Writes an N x D float32 array (rows in
sorted input order; a bag's in message order) and FILE.npy.json naming each row's source.
"""

from __future__ import annotations

import argparse

HELP = "compute global descriptors of KITTI .bin / .pcd files, folders of them, or a bag"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help=".bin / .pcd files, folders of them, or a bag directory")
    parser.add_argument("--model", required=True, help="descriptor model, e.g. scan_context")
    parser.add_argument("--checkpoint", default="", help="trained weights (learned models)")
    parser.add_argument("--params", help="ROS 2 params-file with preprocessing / model settings")
    parser.add_argument("--topic", help="PointCloud2 topic when INPUT is a bag")
    parser.add_argument("--batch", type=int, default=16, help="scans per model call")
    parser.add_argument("--out", required=True, help="output .npy")


def run(args: argparse.Namespace) -> int:
    from lpr_core.config import load_detector_config
    from lpr_ros.describe import describe_inputs, write_descriptors

    overrides = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    config = load_detector_config(args.params, args.model, overrides)
    descriptors, names = describe_inputs(args.inputs, config, topic=args.topic, batch=args.batch)
    write_descriptors(args.out, descriptors, names, config)
    print(f"wrote {descriptors.shape[0]} x {descriptors.shape[1]} descriptors ({config.model}) to {args.out}")
    return 0
