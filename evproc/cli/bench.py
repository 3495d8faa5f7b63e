"""`evproc bench [--json] [--quick] [--stage NAME] [--all]`: throughput of each stage beside its
references, and the peak memory of the run."""

from __future__ import annotations

import dataclasses
import importlib
import json
import resource

import click

FAST_STAGES = ("decode", "packets", "compensation", "detection", "planning")
"""Run by default (about a minute)."""
SLOW_STAGES = ("sim", "sweep", "streaming", "realtime")
"""Minutes each (they generate logs): with --stage NAME or --all."""


def _format_value(value: float, unit: str) -> str:
    if unit == "ev/s":
        return f"{value / 1e6:.1f} Mev/s"
    return f"{value:.4g} {unit}"


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print the rows as a JSON list.")
@click.option("--quick", is_flag=True, help="Shorter runs (noisier figures).")
@click.option("--stage", "stages", multiple=True, type=click.Choice(FAST_STAGES + SLOW_STAGES),
              help="Only these stages (repeatable).")
@click.option("--all", "all_stages", is_flag=True, help="Every stage, the slow ones (simulator, sweep, streaming, realtime) too.")
def bench(as_json: bool, quick: bool, stages: tuple[str, ...], all_stages: bool) -> None:
    """Measure each stage's speed, with a reference run in the same process and the paper's figures."""
    from evproc.bench import BenchRow

    chosen = stages or (FAST_STAGES + SLOW_STAGES if all_stages else FAST_STAGES)
    rows = []
    for stage in chosen:
        click.echo(f"evproc: bench: {stage}", err=True)
        rows.extend(importlib.import_module(f"evproc.bench.{stage}").run(quick=quick))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    rows.append(BenchRow("all", "peak memory of this benchmark process", peak_mb, "MB", paper="200 MB (Section 5.3)"))
    if as_json:
        click.echo(json.dumps([dataclasses.asdict(r) for r in rows], indent=2))
        return
    click.echo("| stage | measurement | value | reference (same run) | ratio | target | paper |")
    click.echo("|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r.ratio:.3g}x" if r.ratio is not None else ""
        click.echo(
            f"| {r.stage} | {r.name} | {_format_value(r.value, r.unit)} | {r.reference or ''} | {ratio} | "
            f"{r.target or ''} | {r.paper or ''} |"
        )
