"""`evproc simulate`: generate a warehouse flight log with ground truth (SPEC §7)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from evproc.errors import UsageError

_FORMAT_SUFFIX = {"mcap": ".mcap", "rosbag1": ".bag", "rosbag2": ""}


@click.command("simulate")
@click.option("--scenario", "scenario", metavar="NAME", help="Scenario to generate (see --list).")
@click.option("--list", "list_", is_flag=True, help="List the scenarios and exit.")
@click.option("--duration", type=float, default=None, metavar="S", help="Duration in seconds (default: the scenario's).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the scene, balls, noise and thresholds.")
@click.option("--out", "out", type=click.Path(dir_okay=True, file_okay=True), default=None,
              help="Output: a file for mcap/rosbag1, a folder for rosbag2 (default: datasets/<scenario>_s<seed>).")
@click.option("--format", "fmt", type=click.Choice(["mcap", "rosbag1", "rosbag2"]), default="mcap", show_default=True)
@click.option("--camera", "camera_file", type=click.Path(exists=False, dir_okay=False), default=None,
              help="YAML with width, height, K (3x3 or 9 numbers), D (plumb_bob) for the event camera.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False), default=None,
              help="evproc configuration YAML; its `sim` section is used.")
@click.option("--force", is_flag=True, help="Overwrite an existing output.")
def simulate(scenario: str | None, list_: bool, duration: float | None, seed: int, out: str | None, fmt: str,
             camera_file: str | None, config_file: str | None, force: bool) -> None:
    """Generate a warehouse flight log with ground truth (events, IMU, depth, odometry, obstacles, labels)."""
    from evproc.sim.scenarios import SCENARIOS, get_scenario

    if list_:
        for spec in SCENARIOS.values():
            click.echo(f"{spec.name:<16} {spec.default_duration_s:5.1f} s  {spec.description}")
        return
    if not scenario:
        raise UsageError("give --scenario NAME (or --list)")
    spec = get_scenario(scenario)
    from evproc.config import Config, load_yaml

    cfg = load_yaml(config_file, Config).sim if config_file else Config().sim
    if camera_file:
        from evproc.io.camera_file import load_camera_yaml
        from evproc.sim.camera import EVENT_FRAME

        camera = load_camera_yaml(camera_file, frame_id=EVENT_FRAME)
    else:
        camera = None
    path = Path(out) if out else Path("datasets") / f"{spec.name}_s{seed}{_FORMAT_SUFFIX[fmt]}"
    from evproc.io.atomic import check_writable
    from evproc.io.writer import LogWriter

    check_writable(path, force)  # before the run, not after minutes of generating
    from evproc.sim.run import simulate as run_simulation

    from evproc.cli.common import ProgressBar

    t0 = time.perf_counter()
    with ProgressBar(f"simulate {spec.name}") as bar, LogWriter(path, fmt=fmt, overwrite=force) as writer:  # type: ignore[arg-type]
        summary = run_simulation(spec.name, writer, duration, seed, cfg, camera, progress=bar.update)
    wall = time.perf_counter() - t0
    rate = summary.n_events / summary.duration_s
    click.echo(f"{path}: {spec.name}, {summary.duration_s:g} s, seed {seed}: {summary.n_events} events "
               f"({rate / 1e6:.2f} Mev/s), {summary.n_depth_frames} depth frames, {summary.n_imu} IMU samples, "
               f"{summary.n_renders} renders in {wall:.1f} s")
