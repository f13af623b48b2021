"""`lpr replay BAG [--params FILE] [--model NAME] [--topic T] [--out FILE.csv]`: the node's detector over a bag."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lpr_core.evaluation import LoopScores
    from lpr_ros.replay import ReplaySummary

HELP = "run the loop-closure detector over a ROS 2 bag (sqlite3 or mcap) and write the candidates as CSV"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="bag directory (or .db3 / .mcap file)")
    parser.add_argument("--params", help="ROS 2 params-file, as given to the node with --params-file")
    parser.add_argument("--model", help="descriptor model (default: the params file's, else scan_context)")
    parser.add_argument("--topic", help="PointCloud2 topic (default: the bag's only PointCloud2 topic)")
    parser.add_argument("--out", help="CSV of candidates: query_stamp,match_stamp,query_id,match_id,distance")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                        help="override one parameter, e.g. -p exclusion_window_s=15 (repeatable)")
    parser.add_argument("--ground-truth", metavar="POSES.TUM", help="score the candidates against a TUM trajectory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from lpr_core.config import load_detector_config
    from lpr_ros.replay import replay_bag, write_candidates_csv

    config = load_detector_config(args.params, args.model, args.param)
    summary = replay_bag(args.bag, config, topic=args.topic, progress=not args.no_progress)
    print(summary.text())
    if args.out:
        write_candidates_csv(args.out, summary.candidates)
        print(f"wrote {len(summary.candidates)} judged candidates ({len(summary.loops)} accepted) to {args.out}")
    if args.ground_truth:
        print(ground_truth_scores(args.ground_truth, summary, config.exclusion_window_s).text())
    return 0


def ground_truth_scores(path: str, summary: ReplaySummary, exclusion_window_s: float) -> LoopScores:
    """Precision and recall of a replay's accepted loops against a TUM ground-truth trajectory, with revisits
    counted under the run's own exclusion window."""
    import numpy as np

    from lpr_core.evaluation import LoopProtocol, score_candidates
    from lpr_core.geometry import read_tum

    stamps, poses = read_tum(path)
    pairs = np.array([(c.query_stamp_ns, c.match_stamp_ns) for c in summary.loops], dtype=np.int64)
    return score_candidates(pairs, np.array(summary.keyframe_stamps_ns, dtype=np.int64), stamps, poses[:, :3, 3],
                            LoopProtocol(exclusion_window_s=exclusion_window_s))
