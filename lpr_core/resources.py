"""Where the package's installed files live: config/ (params files) and checkpoints/ (shipped weights).

Looked up in order: an environment override, the source tree when running from a checkout, the ament index
(share/lpr_ros/<folder> of a colcon install), and this Python prefix's share/lpr_ros/<folder> (pip install).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from lpr_core.errors import ConfigError

PACKAGE = "lpr_ros"
SOURCE_ROOT = Path(__file__).resolve().parents[1]


def share_candidates(folder: str, env: str) -> list[Path]:
    """Every place `folder` may be, most specific first."""
    candidates = [Path(os.environ[env])] if os.environ.get(env) else []
    if (SOURCE_ROOT / "package.xml").is_file():
        candidates.append(SOURCE_ROOT / folder)
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory(PACKAGE)) / folder)
    except (ImportError, LookupError, OSError, ValueError):  # not installed through ament, or no AMENT_PREFIX_PATH
        pass
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / folder)
    return candidates


def config_dir() -> Path:
    """Where config/<model>.yaml live ($LPR_CONFIG_DIR overrides)."""
    candidates = share_candidates("config", "LPR_CONFIG_DIR")
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise ConfigError(f"no lpr_ros config directory found (looked in {', '.join(map(str, candidates))})")


def shipped_checkpoint(model: str) -> Path | None:
    """The trained checkpoint installed with the package for `model` (checkpoints/<model>.pt), if any
    ($LPR_CHECKPOINT_DIR overrides)."""
    for candidate in share_candidates("checkpoints", "LPR_CHECKPOINT_DIR"):
        path = candidate / f"{model}.pt"
        if path.is_file() and path.with_name(path.name + ".json").is_file():
            return path
    return None
