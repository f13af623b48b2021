"""`lpr db info DB` and `lpr db rebuild DB --model NAME [--checkpoint FILE] [--params FILE] [-p NAME=VALUE] [--out NEW]`.

`rebuild` re-describes every keyframe of a saved database from its stored (downsampled) cloud with the model,
weights and preprocessing asked for, keeping keyframe ids, stamps, poses, sessions and clouds, so a saved map
survives new weights or another model. Descriptors made from the stored clouds are close to, not equal to, those
of the raw scans (the clouds are voxel-downsampled for verification): `lpr db rebuild` says how close on the
database's own keyframes it can check. In place, the old database is kept beside it as `<DB>.pre-rebuild-<UTC>`.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lpr_core.database import KeyframeDatabase

HELP = "inspect a keyframe database, or re-describe its keyframes from their stored clouds with another model or weights"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    info = sub.add_parser("info", help="schema, keyframes, sessions and clouds of a database")
    info.add_argument("database", metavar="DB")
    rebuild = sub.add_parser("rebuild", help="re-describe every keyframe from its stored cloud")
    rebuild.add_argument("database", metavar="DB")
    rebuild.add_argument("--model", required=True, help="the model of the rebuilt database")
    rebuild.add_argument("--checkpoint", default="", help="weights (default: the shipped checkpoint; none: untrained)")
    rebuild.add_argument("--params", help="ROS 2 params-file of the node that will use the database")
    rebuild.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE", help="override one parameter")
    rebuild.add_argument("--out", help="write the rebuilt database here (default: in place, the old one kept aside)")


def run(args: argparse.Namespace) -> int:
    from lpr_core.database import KeyframeDatabase

    source = KeyframeDatabase.load(args.database)
    if args.action == "info":
        sessions = sorted({source.keyframe(i).session for i in range(len(source))})
        clouds = sum(source.cloud(i) is not None for i in range(len(source)))
        print(f"{args.database}: {source.schema.describe()}; {len(source)} keyframes in {len(sessions)} session(s), "
              f"{clouds} with a stored cloud")
        return 0
    return rebuild(args, source)


def rebuild(args: argparse.Namespace, source: KeyframeDatabase) -> int:
    import shutil
    import sys
    from datetime import UTC, datetime
    from pathlib import Path

    import numpy as np

    from lpr_core.config import load_detector_config
    from lpr_core.detector import AUTO_VIEWS_REVIEW_KEYFRAMES, LoopClosureDetector, redescribed
    from lpr_core.errors import DatabaseError
    from lpr_core.geometry import azimuth_coverage_deg

    overrides = [*args.param, *([f"checkpoint={args.checkpoint}"] if args.checkpoint else [])]
    config = load_detector_config(args.params, args.model, overrides)
    detector = LoopClosureDetector(config)
    model = detector.model
    # yaw_views 0: the count for the sensor of the stored clouds, judged as the node does, by the widest of the first
    # keyframes (a part sweep at the start does not decide)
    clouds = [c for c in map(source.cloud, range(min(len(source), AUTO_VIEWS_REVIEW_KEYFRAMES + 1))) if c is not None]
    if clouds:
        detector.settle_views(max(clouds, key=azimuth_coverage_deg))
    target, missing = redescribed(source, model, detector.schema(), config.database_index)
    if missing:
        print(f"warning: {missing} keyframe(s) had no stored cloud and were left out", file=sys.stderr)
    if not len(target):
        raise DatabaseError(f"{args.database} holds no keyframe with a stored cloud: nothing to rebuild")
    if args.out:
        target.save(args.out)
        where = args.out
    else:
        path = Path(args.database)
        staging = path.with_name(f".{path.name}.rebuild")
        shutil.rmtree(staging, ignore_errors=True)
        target.save(staging)
        aside = path.with_name(f"{path.name}.pre-rebuild-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}")
        path.rename(aside)
        staging.rename(path)
        where = f"{path} (the old database is {aside})"
    same = (model.name == source.schema.model and target.schema.descriptor_shape == source.schema.descriptor_shape
            and len(target) == len(source))
    note = ""
    if same:
        gaps = [float(model.distance(source.descriptor(i), target.descriptor(i)[None])[0][0]) for i in range(len(target))]
        note = f"; old vs rebuilt descriptor distance median {np.median(gaps):.4f} (threshold {detector.threshold:g})"
    print(f"rebuilt {len(target)} keyframes with {model.name} ({detector.schema().describe()}) into {where}{note}")
    return 0
