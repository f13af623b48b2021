"""`lpr bench [SUITE ...] [--quick] [--json FILE]`: measured latencies (nothing is asserted)."""

from __future__ import annotations

import argparse

HELP = "benchmark message conversion, the simulator, the keyframe database and the per-scan pipeline"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from lpr_ros.benchmarks import SUITES

    parser.add_argument("suites", nargs="*", metavar="SUITE", help=f"any of {', '.join(SUITES)} (default: all)")
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats (a smoke run)")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")


def run(args: argparse.Namespace) -> int:
    import json
    import platform
    from dataclasses import asdict

    from lpr_ros.benchmarks import SUITES, BenchOptions, format_rows, run_suite

    options = BenchOptions(quick=args.quick)
    rows = []
    for name in args.suites or SUITES:
        suite_rows = run_suite(name, options)
        print(format_rows(suite_rows), flush=True)
        rows.extend(suite_rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": platform.platform(), "rows": [asdict(r) for r in rows]}, f, indent=1)
    return 0
