"""`lpr detect DATA... [--params FILE] [--model NAME] [-p NAME=VALUE ...] [--sessions] [--data-option S.N=V] [--out FILE.csv]`.

The node's detector (descriptor candidates + ICP verification, the node's defaults) over pose-labelled data
(npz sequences, KITTI sequence folders, PCD folders with poses, sim:SEED specs, bags), with each scan's pose as
its odometry, scored against those poses: true loops within 3 m, false beyond 20 m, and what verification rejected.
`--sessions` runs the DATA one after another as sessions of one database and counts relocalizations; an npz
sequence split in two (`--split`) makes two sessions of one real place.
"""

from __future__ import annotations

import argparse

HELP = "run the node's detector over pose-labelled sequences and score its loops (and relocalizations) against the poses"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="+", metavar="DATA",
                        help="data specs (lpr_core.datasets): npz, KITTI folder, sim:SEED, ...")
    parser.add_argument("--params", help="ROS 2 params-file, as given to the node")
    parser.add_argument("--model", help="descriptor model (default: the params file's, else scan_context)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE", help="override one parameter")
    parser.add_argument("--sessions", action="store_true", help="each DATA is a later session of the same place")
    parser.add_argument("--split", action="store_true", help="npz DATA: its first and second halves as two sessions")
    parser.add_argument("--odometry", choices=("poses", "drifted", "none"), default="poses",
                        help="what the detector gets as odometry: the data's poses, a drifting odometry made from them "
                             "(--drift), or none (default %(default)s)")
    parser.add_argument("--drift", type=float, default=0.02,
                        help="drifted odometry: scale error and yaw bias (default %(default)s)")
    parser.add_argument("--data-option", action="append", default=[], metavar="SOURCE.NAME=VALUE",
                        help="a data source option, as lpr eval takes it: e.g. sim.scans=300 (value read as YAML)")
    parser.add_argument("--out", help="CSV of every judged candidate (as lpr replay writes it)")


def run(args: argparse.Namespace) -> int:
    from lpr_core.config import load_detector_config
    from lpr_core.datasets.base import open_dataset
    from lpr_core.eval.detection import detect_sequences
    from lpr_ros.commands.eval import data_options
    from lpr_ros.replay import write_candidates_csv

    config = load_detector_config(args.params, args.model, args.param)
    options = data_options(args.data_option)
    sequences = []
    for spec in args.data:
        if args.split:
            halves = [open_dataset(spec, options={**options, "npz_sequence": {**options.get("npz_sequence", {}), "split": half}})
                      for half in ("first", "second")]
            sequences += [s for half in halves for s in half]
        else:
            sequences += open_dataset(spec, options=options)
    scores, judged = detect_sequences(config, sequences, sessions=args.sessions or args.split, odometry=args.odometry,
                                      drift=args.drift)
    names = ", ".join(s.name for s in sequences)
    candidates = (f", candidates up to {scores.candidate_threshold:.4g}" if scores.candidate_threshold > scores.threshold
                  else "")
    print(f"{config.model} (verification {config.verification}, threshold {scores.threshold:.4g}{candidates}, odometry "
          f"{args.odometry}{f' {args.drift:g}' if args.odometry == 'drifted' else ''}) on {names}:")
    print(scores.text())
    if args.out:
        write_candidates_csv(args.out, judged)
        print(f"wrote {len(judged)} judged candidates to {args.out}")
    return 0
