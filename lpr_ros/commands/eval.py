"""`lpr eval --models NAME... --data SPEC... --out DIR [--checkpoint NAME=FILE ...] [-p [NAME:]PARAM=VALUE ...]`:
learned models against Scan Context, MapClosures, a range-height histogram and their own untrained networks, on the
same data in one run; -p sets a node parameter (config/<model>.yaml) of one model or all, e.g. fgf_net:yaw_views=1.

Loop closure by the LoGG3D-Net protocol on every sequence, retrieval by the PointNetVLAD protocol where a dataset
has several runs or sequences, per-scan time of every method (lpr_core.eval.runner). Writes DIR/results.md,
DIR/results.json and PNG plots (PR curves, AR@N curves). A SPEC is what `lpr train` takes; `A+B` makes one dataset
of several specs (e.g. KITTI sequences, whose frames then compete with each other in retrieval).
"""

from __future__ import annotations

import argparse

HELP = "compare learned models with Scan Context, MapClosures and trivial baselines (results.md, results.json, plots)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", nargs="*", default=[], metavar="NAME",
                        help="learned models (fgf_net, mmdf, gcp_net, mpoe_net, ptnet_plt); the references always run")
    parser.add_argument("--data", nargs="+", required=True, metavar="SPEC",
                        help="datasets: sim:SEED[:SENSOR[:TRAJECTORY]], a KITTI sequence (or sequences/) folder, a "
                             "PointNetVLAD root, a PCD folder with poses, an npz sequence, a bag; A+B joins specs")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="NAME=FILE",
                        help="weights of a model (default: the shipped checkpoint; FILE 'none': untrained only)")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="[NAME:]PARAM=VALUE",
                        help="a node parameter of every learned model, or of model NAME only, and of its untrained "
                             "network, e.g. -p fgf_net:yaw_views=1 (value read as YAML)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--poses", default="gt", choices=("gt", "kiss-icp"), help="where a bag's poses come from")
    parser.add_argument("--data-option", action="append", default=[], metavar="SOURCE.NAME=VALUE",
                        help="a data source option, e.g. sim.scans=300 or pointnetvlad.scale_m=25 (value read as YAML)")
    parser.add_argument("--exclusion-window-s", type=float, default=30.0,
                        help="loop closure: only scans older than this match (default 30; short simulated drives: 10)")
    parser.add_argument("--retrieval-m", type=float, nargs="+", default=[25.0], metavar="M",
                        help="retrieval: true match within this (default 25); several: AR@1 and AR@1%% within each, "
                             "from the same descriptors (the AR@N curve: the first)")
    parser.add_argument("--retrieval-exclude-s", type=float, default=0.0,
                        help="leave-one-out retrieval: leave scans of the query's own sequence this close in time out")
    parser.add_argument("--timing-scans", type=int, default=20, help="scans timed per method and dataset (median)")
    parser.add_argument("--map-closures-map-m", type=float, default=100.0,
                        help="MapClosures: a new local map after this much travel (default 100, its pipeline's)")
    parser.add_argument("--no-map-closures", action="store_true", help="leave MapClosures out")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads of the learned models (default 2)")
    parser.add_argument("--no-progress", action="store_true")


def parse_pairs(items: list[str], what: str) -> dict[str, str]:
    """NAME=VALUE items -> dict; a ConfigError names a malformed one."""
    from lpr_core.errors import ConfigError

    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            raise ConfigError(f"{what} {item!r} is not NAME=VALUE")
        out[name.strip()] = value.strip()
    return out


def data_options(items: list[str]) -> dict[str, dict]:
    """SOURCE.NAME=VALUE items -> {source: {name: value}} (values parsed as YAML scalars)."""
    import yaml

    from lpr_core.datasets.base import SOURCES
    from lpr_core.errors import ConfigError

    out: dict[str, dict] = {}
    for dotted, value in parse_pairs(items, "--data-option").items():
        source, _, name = dotted.partition(".")
        if source not in SOURCES or not name:
            raise ConfigError(f"--data-option {dotted!r}: use SOURCE.NAME with SOURCE one of {', '.join(SOURCES)}")
        out.setdefault(source, {})[name] = yaml.safe_load(value)
    return out


def model_params(items: list[str]) -> dict[str, dict]:
    """[NAME:]PARAM=VALUE items -> {model or "": {param: value}} (values parsed as YAML scalars)."""
    import yaml

    from lpr_core.errors import ConfigError

    out: dict[str, dict] = {}
    for key, value in parse_pairs(items, "--param").items():
        model, _, name = key.rpartition(":")
        if not name:
            raise ConfigError(f"--param {key!r} names no parameter")
        out.setdefault(model.strip(), {})[name.strip()] = yaml.safe_load(value)
    return out


def run(args: argparse.Namespace) -> int:
    import shlex
    import sys

    from lpr_core.eval.report import write_report
    from lpr_core.eval.runner import EvalConfig, evaluate

    config = EvalConfig(models=tuple(args.models), data=tuple(args.data),
                        checkpoints=parse_pairs(args.checkpoint, "--checkpoint"), params=model_params(args.param),
                        poses=args.poses,
                        data_options=data_options(args.data_option),
                        exclusion_window_s=args.exclusion_window_s, retrieval_m=args.retrieval_m[0],
                        more_retrieval_m=tuple(args.retrieval_m[1:]),
                        retrieval_exclude_s=args.retrieval_exclude_s, timing_scans=args.timing_scans,
                        map_closures=not args.no_map_closures, map_closures_map_m=args.map_closures_map_m,
                        num_threads=args.threads)
    command = "lpr " + " ".join(shlex.quote(a) for a in getattr(args, "argv", sys.argv[1:]))
    results = evaluate(config, progress=not args.no_progress, command=command)
    written = write_report(results, args.out)
    table = [line for line in written[0].read_text().splitlines() if line.startswith("|")]
    start = next(i for i, line in enumerate(table) if line.startswith("| method"))
    print("\n".join(table[start:]))
    print(f"wrote {', '.join(str(p) for p in written)}")
    return 0
