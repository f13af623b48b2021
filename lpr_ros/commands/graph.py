"""`lpr graph BAG [--ground-truth POSES.TUM] [--params FILE] [-p NAME=VALUE ...] --out DIR`: the back-end end to end.

Reads the bag's points and odometry, detects and verifies loops with the node's detector (every verified loop:
max_loop_rate_hz is 0 unless given), builds a GTSAM pose graph (odometry between-factors, loop factors with the
verified relative pose and covariance under a robust kernel), optimises it and writes DIR/odometry.tum,
DIR/optimized.tum and DIR/graph.png. Its last line is one JSON object: ate_odometry_m, ate_optimized_m (RMSE after
SE(3) alignment; null without ground truth), loops_used, loops_rejected.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from lpr_core.loops import LoopCandidate

HELP = "detect and verify loops in a bag, optimise a GTSAM pose graph, report the ATE before and after"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="bag directory (or .db3 / .mcap file) with PointCloud2 and Odometry")
    parser.add_argument("--ground-truth", metavar="POSES.TUM", help="TUM trajectory of the LiDAR (for the ATE)")
    parser.add_argument("--params", help="ROS 2 params-file, as given to the node")
    parser.add_argument("--model", help="descriptor model (default: the params file's, else scan_context)")
    parser.add_argument("--topic", help="PointCloud2 topic (default: the bag's only one)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                        help="override one parameter (graph.* for the pose graph, e.g. -p graph.robust_kernel=huber)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from lpr_core.config import load_detector_config
    from lpr_core.errors import ConfigError
    from lpr_core.geometry import read_tum, write_tum
    from lpr_core.graph import GraphConfig, ate_rmse, build_pose_graph, optimize
    from lpr_ros.replay import replay_bag

    graph_values = {}
    detector_args = []
    for item in args.param:
        name, _, value = item.partition("=")
        if name.startswith("graph."):
            import yaml

            graph_values[name.removeprefix("graph.")] = yaml.safe_load(value)
        else:
            detector_args.append(item)
    if not any(a.startswith("max_loop_rate_hz=") for a in detector_args):
        detector_args.append("max_loop_rate_hz=0")
    graph_config = GraphConfig.from_dict(graph_values)
    config = load_detector_config(args.params, args.model, detector_args)
    summary = replay_bag(args.bag, config, topic=args.topic, progress=not args.no_progress)
    print(summary.text())
    keep = [i for i, pose in enumerate(summary.keyframe_poses) if pose is not None]
    if len(keep) < 2:
        raise ConfigError(f"bag {args.bag} gives {len(keep)} keyframes with an odometry pose: lpr graph needs the "
                          "bag's nav_msgs/Odometry")
    stamps = [summary.keyframe_stamps_ns[i] for i in keep]
    ids = [summary.keyframe_ids[i] for i in keep]
    odometry = np.stack([summary.keyframe_poses[i] for i in keep])
    pose_graph = build_pose_graph(stamps, odometry, summary.loops, ids, graph_config)
    optimized = optimize(pose_graph, graph_config.max_iterations)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "odometry.tum", np.array(stamps), odometry)
    write_tum(out / "optimized.tum", np.array(stamps), optimized)
    ate_odom = ate_opt = None
    truth = None
    if args.ground_truth:
        truth = read_tum(args.ground_truth)
        ate_odom, ate_opt = (round(ate_rmse(p, stamps, *truth), 4) for p in (odometry, optimized))
    plot_graph(out / "graph.png", stamps, odometry, optimized, truth, summary.loops, ids)
    rejected = sum(not c.accepted for c in summary.candidates)
    print(f"pose graph: {len(stamps)} keyframes, {pose_graph.loops_used} loop factors; wrote {out}/odometry.tum, "
          f"{out}/optimized.tum, {out}/graph.png")
    print(json.dumps({"ate_odometry_m": ate_odom, "ate_optimized_m": ate_opt, "loops_used": pose_graph.loops_used,
                      "loops_rejected": rejected}))
    return 0


def plot_graph(path: Path, stamps: list[int], odometry: np.ndarray, optimized: np.ndarray,
               truth: tuple[np.ndarray, np.ndarray] | None, loops: list[LoopCandidate], ids: list[int]) -> None:
    """Odometry and the optimised trajectory (each rigidly aligned to the ground truth when given), the ground
    truth, and the loop edges."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from lpr_core.graph import aligned_positions

    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    ax.set_aspect("equal")
    tracks = {"odometry": odometry[:, :3, 3], "optimized": optimized[:, :3, 3]}
    if truth is not None:
        ax.plot(truth[1][:, 0, 3], truth[1][:, 1, 3], "-", color="0.3", lw=1.5, label="ground truth")
        tracks = {name: aligned_positions(p, stamps, *truth)[0] for name, p in (("odometry", odometry), ("optimized", optimized))}
    for (name, p), colour in zip(tracks.items(), ("tab:red", "tab:green"), strict=True):
        ax.plot(p[:, 0], p[:, 1], "-", color=colour, lw=1, label=name)
    node = {k: i for i, k in enumerate(ids)}
    optimized_xy = tracks["optimized"]
    ends = [(optimized_xy[node[loop.query_id]], optimized_xy[node[loop.match_id]]) for loop in loops
            if loop.accepted and loop.query_id in node and loop.match_id in node]
    for a, b in ends:  # a loop joins two poses of one place: a short edge, so its ends are marked too
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="tab:blue", lw=0.8)
    if ends:
        xy = np.array([e for pair in ends for e in pair])
        ax.plot(xy[:, 0], xy[:, 1], "o", color="tab:blue", ms=3, mfc="none", label="loop ends")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best")
    ax.set_title(f"pose graph: {len(odometry)} keyframes, {sum(loop.accepted for loop in loops)} loops (blue)")
    fig.savefig(path, bbox_inches="tight")
