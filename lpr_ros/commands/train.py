"""`lpr train --model NAME [--data SPEC...] [--poses gt|kiss-icp] [--config FILE] [--init CHECKPOINT] [--epochs N]
[--device cpu|cuda] --out DIR`.

Trains a learned model with the settings of config/train/<model>.yaml (or --config), on the data specs given
(default: the config's simulated drives), validating every epoch on held-out data; from untrained weights, or with
--init from a checkpoint's (fine-tuning, e.g. the shipped one on your own data: `--init checkpoints/fgf_net.pt`;
epoch 0 of the log then validates that checkpoint). Resumable: run the same
command again after a stop and it continues from DIR/state.pt. Writes DIR/<model>.pt (+ .json sidecar with the
command, commit, data, steps, seed, wall time, validation figures and the calibrated distance_threshold),
DIR/log.csv (an epoch a row), DIR/steps.csv (a step a row: wall and CPU seconds, loss, memory) and DIR/curves.png.
"""

from __future__ import annotations

import argparse

HELP = "train a learned model (resumable; checkpoint + sidecar, CSV log and curves in DIR)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="fgf_net, mmdf, gcp_net, mpoe_net or ptnet_plt")
    parser.add_argument("--data", nargs="+", metavar="SPEC", help="training data: sim:SEED[:SENSOR[:TRAJECTORY]], a KITTI "
                        "sequence folder, a PointNetVLAD root, a PCD folder with poses, an npz sequence or a bag")
    parser.add_argument("--validation", nargs="+", metavar="SPEC", help="held-out validation data (default: the config's)")
    parser.add_argument("--poses", default="gt", choices=("gt", "kiss-icp"), help="where a bag's poses come from")
    parser.add_argument("--config", help="training config (default: config/train/<model>.yaml)")
    parser.add_argument("--params", help="the node's params file for the model (default: config/<model>.yaml)")
    parser.add_argument("--init", metavar="CHECKPOINT", help="start from this checkpoint's weights (fine-tuning; it must "
                        "be of this model, its parameters and preprocessing) instead of untrained ones")
    parser.add_argument("--epochs", type=int, help="epochs (default: the config's)")
    parser.add_argument("--time-budget-min", type=float, help="stop after this many minutes (default: the config's)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: the config's)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--out", required=True, help="output directory (resumes when it holds state.pt)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    import shlex
    import sys

    from lpr_core.train.config import load_train_config
    from lpr_core.train.trainer import train

    overrides: dict = {}
    if args.data:
        overrides["data"] = list(args.data)
    if args.validation:
        overrides["validation"] = list(args.validation)
    if args.epochs:
        overrides["epochs"] = args.epochs
    if args.time_budget_min:
        overrides["time_budget_min"] = args.time_budget_min
    if args.threads:
        overrides["num_threads"] = args.threads
    config = load_train_config(args.model, args.config, overrides)
    if args.poses != "gt":
        from lpr_core.datasets.bag import set_default_poses

        set_default_poses(args.poses)
    command = "lpr " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:]))
    result = train(config, args.out, params_file=args.params, device=args.device, command=command,
                   progress=not args.no_progress, init=args.init)
    figures = ", ".join(f"{k} {v:.3f}" for k, v in result.validation.items())
    print(f"trained {args.model}: {result.epochs_done} epochs, {result.steps} steps in {result.wall_s / 60:.1f} min; "
          f"checkpoint {result.checkpoint} (epoch {result.best_epoch}, the best validated: {figures or 'none'})")
    for views, calibrated in result.calibrated.items():
        print(f"calibrated for the node's yaw_views {views}: distance_threshold {calibrated['val_threshold']:.6g} "
              f"(validation recall@1 {calibrated['val_recall_at_1']:.3f}, F1max {calibrated['val_f1_max']:.3f})")
    return 0
