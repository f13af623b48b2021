"""Latency statistics for benchmarks and diagnostics (measured, never asserted)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Timing:
    """Latency summary in milliseconds over n calls."""

    n: int
    p50_ms: float
    p90_ms: float
    mean_ms: float
    max_ms: float

    @classmethod
    def from_seconds(cls, samples_s: list[float] | np.ndarray) -> Timing:
        ms = np.asarray(samples_s, dtype=np.float64) * 1e3
        if ms.size == 0:
            return cls(0, float("nan"), float("nan"), float("nan"), float("nan"))
        return cls(int(ms.size), float(np.percentile(ms, 50)), float(np.percentile(ms, 90)), float(ms.mean()), float(ms.max()))


def time_calls(fn: Callable[[], object], repeat: int = 20, warmup: int = 2) -> Timing:
    """Call fn warmup + repeat times; the Timing of the last `repeat` calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return Timing.from_seconds(samples)
