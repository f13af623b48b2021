"""`lpr`: the command-line tools (sim, replay, train, eval, cache, bench, ...). Each subcommand is one module in
lpr_ros/commands/ with HELP, add_arguments(parser) and run(args) -> exit code; heavy imports stay inside run()."""

from __future__ import annotations

import argparse
import importlib
import sys

from lpr_core.errors import LprError

COMMANDS = ("sim", "replay", "play", "descriptors", "models", "train", "calibrate", "eval", "detect", "graph", "db",
            "cache", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lpr", description="LiDAR place recognition and loop-closure tools for ROS 2")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"lpr_ros.commands.{name}")
        command = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(command)
        command.set_defaults(run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what the user typed (sidecars record the command)
    try:
        return int(args.run(args))
    except LprError as exc:
        print(f"lpr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `lpr models --json | head`: the reader left; say nothing more
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
