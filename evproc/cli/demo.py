"""`evproc demo [--out DIR]`: simulate short `sequences` and `ball` logs and report on them."""

from __future__ import annotations

from pathlib import Path

import click

DEMO_LOGS = (("sequences", 12.0, 1), ("ball", 10.0, 1))
"""(scenario, duration s, seed) of the demo logs; seed 1 is an evaluation seed (tuning used 0)."""


@click.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("reports") / "demo", show_default=True,
              help="Report folder.")
@click.option("--datasets", type=click.Path(path_type=Path), default=Path("datasets"), show_default=True,
              help="Where the simulated logs go (reused when already there).")
@click.option("--force", is_flag=True, help="Replace an existing report folder.")
def demo(out: Path, datasets: Path, force: bool) -> None:
    """Simulate the demo logs (reused if present: same seed, same events), then `evproc report` on them."""
    from evproc.cli.common import ProgressBar
    from evproc.config import Config
    from evproc.io.writer import LogWriter
    from evproc.report.build import build_report
    from evproc.sim.run import simulate

    logs = []
    for scenario, duration, seed in DEMO_LOGS:
        path = datasets / f"demo_{scenario}_s{seed}.mcap"
        if not path.exists():
            click.echo(f"evproc: demo: simulating {scenario} ({duration:g} s, seed {seed}) -> {path}", err=True)
            with ProgressBar(f"simulate {scenario}") as bar, LogWriter(path, "mcap") as writer:
                simulate(scenario, writer, duration_s=duration, seed=seed, progress=bar.update)
        logs.append(path)
    build_report(logs, out, Config(), plan_seeds=10, force=force,
                 echo=lambda s: click.echo(f"evproc: demo: {s}", err=True))  # fmt: skip
    click.echo(f"wrote {out}/index.html and {out}/index.md")
