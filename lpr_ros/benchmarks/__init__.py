"""`lpr bench`: benchmark suites, one module each, every one a `run(options) -> list[BenchRow]`.

Figures are measured on the machine that runs them and printed as a table; nothing here asserts a time.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path

from lpr_core.timing import Timing

SUITES = ("conversion", "sim", "database", "pipeline", "nn_blocks", "models", "verify", "transport", "soak")


@dataclass(frozen=True)
class BenchOptions:
    quick: bool = False  # fewer sizes / repeats, for a smoke run
    seed: int = 0


@dataclass(frozen=True)
class BenchRow:
    suite: str
    case: str
    timing: Timing
    extra: dict[str, float | int | str] = field(default_factory=dict)


def real_data_dir() -> Path | None:
    """The real scans in ../shared/data/real (or $LPR_REAL_DATA), or None when absent."""
    beside_repo = Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
    candidates = [os.environ.get("LPR_REAL_DATA", ""), str(beside_repo)]
    for candidate in candidates:
        if candidate and Path(candidate).is_dir():
            return Path(candidate)
    return None


def run_suite(name: str, options: BenchOptions) -> list[BenchRow]:
    if name not in SUITES:
        raise ValueError(f"unknown benchmark suite {name!r}; choose from {', '.join(SUITES)}")
    module = importlib.import_module(f"lpr_ros.benchmarks.{name}")
    return module.run(options)


def format_rows(rows: list[BenchRow]) -> str:
    lines = [f"{'suite':<11} {'case':<46} {'n':>5} {'p50 ms':>9} {'p90 ms':>9} {'mean ms':>9}  extra"]
    for r in rows:
        t = r.timing
        extra = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.extra.items())
        lines.append(f"{r.suite:<11} {r.case:<46} {t.n:>5} {t.p50_ms:>9.3f} {t.p90_ms:>9.3f} {t.mean_ms:>9.3f}  {extra}")
    return "\n".join(lines)
