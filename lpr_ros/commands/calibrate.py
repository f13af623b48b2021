"""`lpr calibrate --model NAME [--checkpoint FILE] [--yaw-views N...] [--validation SPEC...] [--config FILE]`.

Calibrates a checkpoint's distance_threshold for other yaw_views (or other validation data: your own recordings)
on held-out data, the way `lpr train` calibrates the training's one, and records it in the checkpoint's sidecar
(`distance_thresholds`, by yaw_views, with the command and figures under `calibration`). The node, `lpr replay`
and `lpr eval` take the threshold for the yaw_views they run with (lpr_core/train/calibrate.py).
"""

from __future__ import annotations

import argparse

HELP = "calibrate a checkpoint's distance_threshold for yaw_views (or your data) into its sidecar"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="fgf_net, mmdf, gcp_net, mpoe_net or ptnet_plt")
    parser.add_argument("--checkpoint", default="", help="the checkpoint (default: the shipped one)")
    parser.add_argument("--yaw-views", type=int, nargs="+", default=[2], metavar="N",
                        help="yaw_views to calibrate for (default 2; 0: 1 and 2, the counts yaw_views 0 may choose)")
    parser.add_argument("--validation", nargs="+", metavar="SPEC", help="held-out data (default: the training config's)")
    parser.add_argument("--config", help="training config (default: config/train/<model>.yaml)")
    parser.add_argument("--params", help="the node's params file for the model (default: config/<model>.yaml)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: the config's)")


def run(args: argparse.Namespace) -> int:
    import shlex
    import sys

    from lpr_core.train.calibrate import calibrate
    from lpr_core.train.config import load_train_config

    overrides: dict = {}
    if args.validation:
        overrides["validation"] = list(args.validation)
    if args.threads:
        overrides["num_threads"] = args.threads
    config = load_train_config(args.model, args.config, overrides)
    command = "lpr " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:]))
    results = calibrate(config, args.checkpoint, list(args.yaw_views), params_file=args.params, command=command)
    for views, figures in results.items():
        print(f"{args.model} yaw_views {views}: distance_threshold {figures['val_threshold']:.6g} (validation "
              f"recall@1 {figures['val_recall_at_1']:.3f}, F1max {figures['val_f1_max']:.3f})")
    return 0
