"""`evproc bench [--json] [--quick] [--stage NAME]`: throughput of each stage beside its references."""

from __future__ import annotations

import dataclasses
import importlib
import json

import click

STAGES = ("decode", "packets", "sim", "compensation", "detection", "planning")


def _format_value(value: float, unit: str) -> str:
    if unit == "ev/s":
        return f"{value / 1e6:.1f} Mev/s"
    return f"{value:.4g} {unit}"


@click.command()
@click.option("--json", "as_json", is_flag=True, help="Print the rows as a JSON list.")
@click.option("--quick", is_flag=True, help="Shorter runs (noisier figures).")
@click.option("--stage", "stages", multiple=True, type=click.Choice(STAGES), help="Only these stages (repeatable).")
def bench(as_json: bool, quick: bool, stages: tuple[str, ...]) -> None:
    """Measure each stage's speed, with a reference run in the same process and the paper's figures."""
    rows = []
    for stage in stages or STAGES:
        try:
            module = importlib.import_module(f"evproc.bench.{stage}")
        except ModuleNotFoundError:
            continue
        rows.extend(module.run(quick=quick))
    if as_json:
        click.echo(json.dumps([dataclasses.asdict(r) for r in rows], indent=2))
        return
    click.echo("| stage | measurement | value | reference | ratio | target | paper |")
    click.echo("|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = f"{r.ratio:.1f}x" if r.ratio is not None else ""
        click.echo(
            f"| {r.stage} | {r.name} | {_format_value(r.value, r.unit)} | {r.reference or ''} | {ratio} | "
            f"{r.target or ''} | {r.paper or ''} |"
        )
