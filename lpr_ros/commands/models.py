"""`lpr models [--json]`: every registered model with its descriptor size, parameter count, input points,
whether it needs a camera, and its shipped checkpoint (null when none is installed)."""

from __future__ import annotations

import argparse
from typing import Any

HELP = "list the descriptor models: descriptor size, parameters, input points, camera, shipped checkpoint"
FIELDS = ("name", "descriptor_dim", "parameters", "input_points", "needs_camera", "checkpoint")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="a JSON list of objects with exactly the keys " + ", ".join(FIELDS))


def model_rows() -> list[dict[str, Any]]:
    """One row per registered model, built with its config/<model>.yaml defaults (weights are not loaded)."""
    import math

    from lpr_core.config import DetectorConfig, resolve_params
    from lpr_core.errors import ConfigError
    from lpr_core.models import REGISTRY, build_model
    from lpr_core.resources import shipped_checkpoint

    rows = []
    for name in REGISTRY:
        try:
            params = resolve_params({"model": name})
        except ConfigError:
            rows.append({"name": name, **dict.fromkeys(FIELDS[1:]), "needs_camera": None})
            continue
        config = DetectorConfig.from_params({**params, "checkpoint": "none"} if _learned(name) else params)
        model = build_model(name, config.model_params, config.preprocessing)
        shipped = shipped_checkpoint(name)
        rows.append({"name": name, "descriptor_dim": math.prod(model.descriptor_shape), "parameters": model.parameter_count,
                     "input_points": model.input_points, "needs_camera": model.needs_camera,
                     "checkpoint": str(shipped) if shipped else None})
    return rows


def _learned(name: str) -> bool:
    from lpr_core.models import model_class

    return model_class(name).needs_checkpoint


def run(args: argparse.Namespace) -> int:
    import json

    rows = model_rows()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'model':<13} {'descriptor':>10} {'parameters':>11} {'points':>7} {'camera':>6}  checkpoint")
    for r in rows:
        if r["descriptor_dim"] is None:
            print(f"{r['name']:<13} {'(not implemented yet)':>37}")
            continue
        points = r["input_points"] if r["input_points"] is not None else "all"
        print(f"{r['name']:<13} {r['descriptor_dim']:>10} {r['parameters']:>11,} {points!s:>7} "
              f"{'yes' if r['needs_camera'] else 'no':>6}  {r['checkpoint'] or '-'}")
    return 0
