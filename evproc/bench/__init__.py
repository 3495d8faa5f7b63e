"""Benchmarks behind `evproc bench`: one module per stage, each with `run(quick: bool) -> list[BenchRow]`.

A row is a measured figure, optionally beside a reference measured in the same process (so the
ratio means something on a noisy machine) and the paper's figure for the same quantity.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class BenchRow:
    stage: str
    name: str
    value: float
    unit: str
    reference: str | None = None
    ratio: float | None = None
    target: str | None = None
    paper: str | None = None


def best_seconds(func: Callable[[], object], budget_s: float, min_runs: int = 3) -> float:
    """Wall time (s) of the fastest of repeated calls of `func`: at least `min_runs`, and as many
    as fit in `budget_s` (the minimum is the figure least disturbed by a noisy machine)."""
    best = float("inf")
    runs, start = 0, time.perf_counter()
    while runs < min_runs or time.perf_counter() - start < budget_s:
        t0 = time.perf_counter()
        func()
        best = min(best, time.perf_counter() - t0)
        runs += 1
    return best
