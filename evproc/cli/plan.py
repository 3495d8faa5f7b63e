"""`evproc plan`: APF planner, open-loop replay on a log or closed-loop benchmark (SPEC §6).

Open loop:   `evproc plan LOG --tracks DIR/tracks.csv [--goal x,y,z] [--planner apf-rot] [--out DIR]`
             writes `commands.csv`, `commands.png` and `plan_config.yaml` (default out: the tracks'
             folder, whose `config.yaml` is detection's and stays untouched).
Closed loop: `evproc plan --scenario NAME|all [--planner NAME|all] [--seeds N] [--out DIR]`
             writes `metrics.csv`, `summary.md`, `trajectories_<scenario>.png` and `config.yaml`.
"""

from __future__ import annotations

import math
from pathlib import Path

import click

from evproc.cli.common import io_config_from, io_options, with_io_options
from evproc.errors import InputError, UsageError
from evproc.planning import PLANNERS, SCENARIOS

TRACK_COLUMNS = ("t_ns", "track_id", "x_w_m", "y_w_m", "z_w_m", "vx_w_m_s", "vy_w_m_s", "vz_w_m_s", "radius_m")


def _parse_goal(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(v) for v in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or not all(math.isfinite(v) for v in parts):
        raise UsageError(f"--goal must be x,y,z in metres, got {text!r}")
    return parts  # type: ignore[return-value]


def read_tracks(path: Path):
    """`tracks.csv` (SPEC §8) → `TrackTable`; raises `InputError` naming missing columns."""
    import numpy as np
    import pandas as pd

    from evproc.planning import TrackTable

    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except pd.errors.EmptyDataError:
        raise InputError("empty file (no header)", path) from None
    except (OSError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise InputError(f"not a readable CSV: {exc}", path) from None
    missing = [c for c in TRACK_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"missing column(s) {', '.join(missing)}", path)
    df = df.dropna(subset=list(TRACK_COLUMNS)).sort_values("t_ns", kind="stable")
    try:
        return TrackTable(
            df["t_ns"].to_numpy(np.int64), df["track_id"].to_numpy(np.int64),
            df[["x_w_m", "y_w_m", "z_w_m"]].to_numpy(float), df[["vx_w_m_s", "vy_w_m_s", "vz_w_m_s"]].to_numpy(float),
            df["radius_m"].to_numpy(float),
        )
    except (ValueError, TypeError) as exc:
        raise InputError(f"non-numeric values in the track columns: {exc}", path) from None


def read_poses(log_path: Path, io_config):
    """Recorded odometry of a log → (t_ns (N,), p (N,3), v (N,3) or None, yaw (N,))."""
    import numpy as np

    from evproc.io.reader import open_log

    t, p, v, yaw = [], [], [], []
    with open_log(log_path, io_config) as log:
        log.require("odometry")
        for _, od in log.iter_streams({"odometry"}):
            if t and od.t_ns <= t[-1]:
                continue  # duplicate or out-of-order stamps
            t.append(od.t_ns)
            p.append(np.asarray(od.p_world_m, dtype=float))
            v.append(None if od.v_world_m_s is None else np.asarray(od.v_world_m_s, dtype=float))
            R = np.asarray(od.R_world_body, dtype=float)
            yaw.append(math.atan2(R[1, 0], R[0, 0]))
    if len(t) < 1:
        raise InputError("the odometry stream holds no messages", log_path)
    vel = None if any(x is None for x in v) else np.vstack(v)
    return np.asarray(t, dtype=np.int64), np.vstack(p), vel, np.asarray(yaw)


def _write_text(path: Path, text: str, force: bool) -> None:
    from evproc.io.atomic import atomic_output

    with atomic_output(path, overwrite=force) as tmp:
        tmp.write_text(text)


def _write_csv(path: Path, frame, force: bool) -> None:
    from evproc.io.atomic import atomic_output

    with atomic_output(path, overwrite=force) as tmp:
        frame.to_csv(tmp, index=False)


def _write_figure(path: Path, fig, force: bool) -> None:
    import matplotlib.pyplot as plt

    from evproc.io.atomic import atomic_output

    try:
        with atomic_output(path, overwrite=force) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)


def _check_outputs(paths: list[Path], force: bool) -> None:
    from evproc.io.atomic import check_writable

    for p in paths:
        check_writable(p, force)


@click.command("plan")
@click.argument("log", required=False, type=click.Path(path_type=Path))
@click.option("--tracks", type=click.Path(path_type=Path), help="Open loop: tracks.csv of the detection stage.")
@click.option("--goal", default=None, help="Open loop: goal x,y,z in W (m); default the last recorded position.")
@click.option("--planner", type=click.Choice([*PLANNERS, "all"]), default=None,
              help="Planner (open loop: default apf-rot; closed loop: default all).")
@click.option("--scenario", type=click.Choice([*SCENARIOS, "all"]), default=None,
              help="Closed loop: run this scenario (all: every one) on the kinematic UAV.")
@click.option("--seeds", type=click.IntRange(min=1), default=10, show_default=True,
              help="Closed loop: seeds 0..N-1 per planner and scenario.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output folder (open loop: default the tracks' folder; closed loop: reports/plan-bench).")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="YAML configuration (the `planning` section is used).")
@click.option("--no-figures", is_flag=True, help="Skip the PNG figures.")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@io_options
def plan(log: Path | None, tracks: Path | None, goal: str | None, planner: str | None, scenario: str | None,
         seeds: int, out: Path | None, config_path: Path | None, no_figures: bool, force: bool, **io_kwargs) -> None:
    """APF planner with rotational force: open-loop replay on LOG, or the closed-loop benchmark."""
    from evproc.config import Config, dump_yaml, load_yaml

    cfg = load_yaml(config_path) if config_path is not None else Config()
    cfg.io = with_io_options(cfg.io, io_config_from(io_kwargs))
    if (log is None) == (scenario is None):
        raise UsageError("give either LOG --tracks FILE (open-loop replay) or --scenario NAME (closed loop)")
    if scenario is not None:
        if tracks is not None or goal is not None:
            raise UsageError("--tracks and --goal belong to the open-loop replay, not to --scenario")
        out = out or Path("reports") / "plan-bench"
        _closed_loop(cfg, scenario, planner or "all", seeds, out, no_figures, force)
        config_name = "config.yaml"
    else:
        if tracks is None:
            raise UsageError("open-loop replay needs --tracks DIR/tracks.csv")
        if planner == "all":
            raise UsageError("open-loop replay runs one planner; --planner all is for --scenario")
        out = out or tracks.parent
        _open_loop(cfg, log, tracks, goal, planner or "apf-rot", out, no_figures, force)
        config_name = "plan_config.yaml"  # the tracks' folder holds detection's config.yaml
    _write_text(out / config_name, dump_yaml(cfg), force)


def _open_loop(cfg, log: Path, tracks_path: Path, goal: str | None, planner: str, out: Path,
               no_figures: bool, force: bool, stdout: bool = True) -> None:
    import pandas as pd

    from evproc.planning import replay

    outputs = [out / "commands.csv", out / "plan_config.yaml"] + ([] if no_figures else [out / "commands.png"])
    _check_outputs(outputs, force)
    track_table = read_tracks(tracks_path)
    t_ns, p, v, yaw = read_poses(log, cfg.io)
    goal_m = _parse_goal(goal) if goal is not None else tuple(float(x) for x in p[-1])
    cols = replay(t_ns, p, v, yaw, track_table, goal_m, planner, cfg.planning)
    _write_csv(out / "commands.csv", pd.DataFrame(cols), force)
    if not no_figures:
        from evproc.report.plan_figures import commands_figure

        _write_figure(out / "commands.png", commands_figure(cols, planner, goal_m), force)
    n_coll = int(cols["collision"].sum())
    if stdout:
        click.echo(f"{out / 'commands.csv'}: {len(cols['t_ns'])} commands ({planner}), "
                   f"{n_coll} with a predicted collision, goal {goal_m}")


def _closed_loop(cfg, scenario: str, planner: str, seeds: int, out: Path, no_figures: bool, force: bool) -> None:
    import pandas as pd

    from evproc.planning import benchmark, summarize, summary_markdown

    scenarios = list(SCENARIOS) if scenario == "all" else [scenario]
    planners = list(PLANNERS) if planner == "all" else [planner]
    outputs = [out / "metrics.csv", out / "summary.md", out / "config.yaml"]
    if not no_figures:
        outputs += [out / f"trajectories_{s}.png" for s in scenarios]
    _check_outputs(outputs, force)
    from evproc.cli.common import ProgressBar

    with ProgressBar("plan closed loop") as bar:
        rows, examples = benchmark(scenarios, planners, seeds, cfg.planning, progress=bar.update)
    summary = summarize(rows)
    uc, sc_cfg = cfg.planning.uav, cfg.planning.scenario
    head = (
        f"# Closed-loop planner benchmark\n\n{seeds} seed(s) per scenario and planner; kinematic UAV "
        f"(lag {uc.tau_s} s, {uc.a_max_m_s2} m/s², {uc.v_max_m_s} m/s, dt {uc.dt_s} s); obstacles observed "
        f"{1000 * sc_cfg.latency_s:.0f} ms late with {100 * sc_cfg.pos_noise_m:.0f} cm noise within "
        f"{sc_cfg.sense_range_m:.0f} m; success = goal within {sc_cfg.goal_tolerance_m} m in "
        f"{sc_cfg.time_limit_s:.0f} s without collision.\n\n"
    )
    _write_csv(out / "metrics.csv", pd.DataFrame(rows), force)
    _write_text(out / "summary.md", head + summary_markdown(summary), force)
    if not no_figures:
        from evproc.report.plan_figures import trajectory_figure

        for scen, (sc, results) in examples.items():
            _write_figure(out / f"trajectories_{scen}.png", trajectory_figure(sc, results), force)
    click.echo(summary_markdown(summary), nl=False)
