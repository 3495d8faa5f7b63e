"""`evproc export LOG --out FILE`: the decoded events as `.npz` or `.txt`."""

from __future__ import annotations

from pathlib import Path

import click

from evproc.cli.common import io_config_from, io_options, read_report
from evproc.errors import UsageError


@click.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), help="Output .npz or .txt file.")
@click.option("--relative", is_flag=True, help=".txt only: times relative to the first event.")
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@io_options
def export(log: Path, out: Path, relative: bool, force: bool, **kwargs: object) -> None:
    """Write LOG's decoded events to OUT: .npz (t_ns int64, x/y uint16, p int8 ±1) or .txt
    (`t_seconds x y polarity01` per line, the Event Camera Dataset layout)."""
    from evproc.io import export as exporter
    from evproc.io.atomic import atomic_output
    from evproc.io.reader import open_log

    suffix = out.suffix.lower()
    if suffix not in (".npz", ".txt"):
        raise UsageError(f"{out}: output must end in .npz or .txt")
    if relative and suffix == ".npz":
        raise UsageError(f"{out}: --relative is for .txt outputs (.npz keeps the log's times in ns)")
    with open_log(log, io_config_from(kwargs)) as opened:
        opened.require("events")
        chunks = (item for _kind, item in opened.iter_streams(["events"]))
        with atomic_output(out, overwrite=force, inputs=[log]) as tmp:
            triggers = 0
            if suffix == ".npz":
                written, triggers = exporter.write_npz(tmp, chunks)
            else:
                written = exporter.write_txt(tmp, chunks, relative=relative)
                triggers = opened.stats.triggers
        notes = read_report(opened)
    kept = "written as trigger_* arrays" if suffix == ".npz" else "not written to .txt (use .npz)"
    click.echo(f"wrote {written} events to {out}" + (f"; {triggers} external triggers {kept}" if triggers else ""), err=True)
    for line in notes:
        click.echo(f"  {line}", err=True)
