"""`evproc plan`: closed-loop benchmark and open-loop replay from the CLI (outputs, exit codes)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evproc.io.writer import LogWriter
from evproc.types import Odometry
from tests.cli.run import run

T0 = 1_700_000_000 * 1_000_000_000
R_YAW90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def replay_inputs(tmp_path_factory):
    """A log with odometry along +y at 2 m/s (200 Hz, 1.5 s) and a ball track coming head-on."""
    d = tmp_path_factory.mktemp("plan")
    log = d / "flight.mcap"
    with LogWriter(log, "mcap") as w:
        for k in range(300):
            w.write_odometry("/ground_truth/odometry", Odometry(
                T0 + k * 5_000_000, np.array([0.0, 0.01 * k, 1.0]), R_YAW90, np.array([0.0, 2.0, 0.0]), np.zeros(3)))
    rows = [dict(t_ns=T0 + k * 10_000_000, track_id=3, x_w_m=0.1, y_w_m=6.0 - 0.1 * k, z_w_m=1.0, vx_w_m_s=0.0,
                 vy_w_m_s=-10.0, vz_w_m_s=0.0, radius_m=0.15, ttc_s=0.5, miss_distance_m=0.1, collision=True)
            for k in range(40)]
    pd.DataFrame(rows).to_csv(d / "tracks.csv", index=False)
    (d / "config.yaml").write_text("detection's\n")  # as `evproc detect` leaves beside tracks.csv
    return d, log


def test_closed_loop_writes_metrics_summary_figure(tmp_path):
    out = tmp_path / "bench"
    code, stdout, err = run("plan", "--scenario", "local-minimum", "--planner", "all", "--seeds", "1", "--out", out)
    assert code == 0, err
    m = pd.read_csv(out / "metrics.csv")
    assert list(m.columns) == ["planner", "scenario", "seed", "success", "collision", "min_clearance_m",
                               "path_length_m", "max_jerk", "time_to_goal_s"]
    assert dict(zip(m["planner"], m["success"])) == {"apf-rot": True, "apf": False, "roll": True}
    summary = (out / "summary.md").read_text()
    assert "| local-minimum | apf-rot | 1 | 100 % | 0 |" in summary
    assert "| local-minimum | apf | 1 | 0 % | 0 |" in summary
    assert (out / "trajectories_local-minimum.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "planning:" in (out / "config.yaml").read_text()
    code, _, err = run("plan", "--scenario", "local-minimum", "--seeds", "1", "--out", out)
    assert code == 3 and "exists already" in err  # no clobbering without --force


def test_open_loop_replay(replay_inputs):
    d, log = replay_inputs
    code, stdout, err = run("plan", log, "--tracks", d / "tracks.csv", "--goal", "0,20,1", "--force")
    assert code == 0, err
    c = pd.read_csv(d / "commands.csv")
    assert len(c) == 150 and c["t_ns"].iloc[0] == T0  # 200 Hz poses decimated to 10 ms
    assert c["yaw_rad"].iloc[0] == pytest.approx(np.pi / 2)
    first = c.iloc[0]
    assert bool(first["collision"]) and first["n_obstacles"] == 1
    # the ball is head-on a little to the right: the command swerves left (−x) and brakes
    assert first["vx_cmd_m_s"] < -0.5 and first["f_rot_x_m_s"] < 0
    assert np.hypot(first["vx_cmd_m_s"], first["vy_cmd_m_s"]) == pytest.approx(3.0)
    assert (c["n_obstacles"].iloc[-20:] == 0).all()  # track ended and aged out
    assert (d / "commands.png").exists() and "planning:" in (d / "plan_config.yaml").read_text()
    assert (d / "config.yaml").read_text() == "detection's\n"  # the tracks' folder's own config untouched


def test_open_loop_default_goal_is_last_position(replay_inputs, tmp_path):
    d, log = replay_inputs
    code, stdout, err = run("plan", log, "--tracks", d / "tracks.csv", "--out", tmp_path, "--no-figures")
    assert code == 0, err
    assert "goal (0.0, 2.99, 1.0)" in stdout
    assert not (tmp_path / "commands.png").exists()


@pytest.mark.parametrize("args", [
    [],  # neither mode
    ["--scenario", "head-on", "--tracks", "x.csv"],
    ["LOG"],  # open loop without --tracks
    ["LOG", "--tracks", "TRACKS", "--planner", "all"],
    ["LOG", "--tracks", "TRACKS", "--goal", "1,2"],
])
def test_usage_errors(args, replay_inputs):
    d, log = replay_inputs
    args = [str(log) if a == "LOG" else str(d / "tracks.csv") if a == "TRACKS" else a for a in args]
    code, _, err = run("plan", *args, "--out", str(d / "unused"))
    assert code == 2, err
    assert err.startswith("evproc: error:")


def test_tracks_missing_columns(replay_inputs, tmp_path):
    d, log = replay_inputs
    bad = tmp_path / "tracks.csv"
    pd.DataFrame({"t_ns": [T0], "track_id": [1]}).to_csv(bad, index=False)
    code, _, err = run("plan", log, "--tracks", bad)
    assert code == 3 and "missing column(s) x_w_m" in err and str(bad) in err
