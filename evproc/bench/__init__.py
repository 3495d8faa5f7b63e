"""Benchmarks behind `evproc bench`: one module per stage, each with `run(quick: bool) -> list[BenchRow]`.

A row is a measured figure, optionally beside a reference measured in the same process (so the
ratio means something on a noisy machine) and the paper's figure for the same quantity.
"""

from __future__ import annotations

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
