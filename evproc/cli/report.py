"""`evproc report LOG [LOG ...]`: every stage on the logs, one report with tables and figures."""

from __future__ import annotations

from pathlib import Path

import click

from evproc.cli.common import io_config_from, io_options, with_io_options


def load_config(config_path: Path | None, io_kwargs: dict, methods: str | None):
    """The configuration from `--config` (or defaults), with the command line's overrides."""
    from evproc.config import Config, load_yaml

    cfg = load_yaml(config_path) if config_path is not None else Config()
    cfg.io = with_io_options(cfg.io, io_config_from(io_kwargs))
    if methods:
        from evproc.errors import UsageError

        chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
        unknown = [m for m in chosen if m not in ("none", "linear", "nonlinear", "rigid")]
        if unknown or not chosen:
            raise UsageError(f"--methods: unknown method(s) {', '.join(unknown) or '(none given)'}")
        cfg.compensation.methods = chosen
    return cfg


@click.command()
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Report folder (default reports/<log name>/, or reports/report/ for several logs).")
@click.option("--methods", default=None, help="Compensation methods, comma-separated (default all four).")
@click.option("--plan-seeds", type=click.IntRange(min=0), default=10, show_default=True,
              help="Seeds of the closed-loop planner benchmark (0: skip it).")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None, help="YAML configuration.")
@click.option("--force", is_flag=True, help="Replace an existing report folder.")
@io_options
def report(logs: tuple[Path, ...], out: Path | None, methods: str | None, plan_seeds: int, config_path: Path | None,
           force: bool, **io_kwargs: object) -> None:  # fmt: skip
    """Run compensation, detection, tracking and the planner on LOGS; write index.md, a self-contained
    index.html, the figures, every stage's CSVs and metrics and config.yaml."""
    from evproc.report.build import build_report

    cfg = load_config(config_path, io_kwargs, methods)
    if out is None:
        out = Path("reports") / (logs[0].stem if len(logs) == 1 else "report")
    build_report(list(logs), out, cfg, plan_seeds=plan_seeds, force=force,
                 echo=lambda s: click.echo(f"evproc: report: {s}", err=True))  # fmt: skip
    click.echo(f"wrote {out}/index.html and {out}/index.md")
