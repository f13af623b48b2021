"""Subcommands of `lpr`, one module each (see lpr_ros/cli.py)."""
