"""`evproc compensate` end to end on small synthetic logs: files, columns, values, errors, --force."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from evproc.config import Config, load_yaml
from tests.cli.run import check_full_disk_left_nothing, full_disk_on, run
from tests.test_pipeline import SPIN, STILL, write_spin_log

DENSITY_COLUMNS = ["window", "t_start_ns", "t_end_ns", "segment", "method", "events", "pixels", "density",
                   "contrast", "outside_fraction"]


@pytest.fixture(scope="module")
def spin_log(tmp_path_factory) -> Path:
    return write_spin_log(tmp_path_factory.mktemp("cmp") / "spin.mcap", events_per_window=2000)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_writes_the_files_with_the_columns_and_the_expected_order(spin_log, tmp_path):
    out = tmp_path / "out"
    code, stdout, err = run("compensate", spin_log, "--out", out, "--images", "2")
    assert code == 0, err
    names = {p.name for p in out.iterdir()}
    assert {"density.csv", "density_table.csv", "density_table.md", "config.yaml", "summary.json",
            "windows.csv", "images"} <= names
    assert len(list((out / "images").glob("window_*.png"))) == 2
    with open(out / "density.csv", newline="") as f:
        assert next(csv.reader(f)) == DENSITY_COLUMNS
    rows = read_csv(out / "density.csv")
    assert len(rows) == 4 * (STILL + SPIN)
    for w in range(STILL, STILL + SPIN):
        d = {r["method"]: float(r["density"]) for r in rows if int(r["window"]) == w}
        assert d["nonlinear"] > 1.5 * d["none"] and d["linear"] > 1.5 * d["none"] and d["rigid"] > 1.5 * d["none"]
    table = {r["segment"]: r for r in read_csv(out / "density_table.csv")}
    assert list(table) == ["still", "spin", "all"]
    assert int(table["spin"]["windows"]) == SPIN
    assert float(table["spin"]["gain_none_pct"]) < -30  # none is far below linear while spinning
    assert abs(float(table["still"]["gain_rigid_pct"])) < 1e-6  # nothing to compensate
    md = (out / "density_table.md").read_text()
    assert "| spin | 4 |" in md and "nonlinear vs linear (%)" in md
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pipeline"]["windows"] == STILL + SPIN and summary["skipped_methods"] == {}
    assert summary["reader"]["events"] == summary["sync"]["events"] > 0
    assert "| spin |" in stdout and "windows (10 ms)" in err
    cfg = load_yaml(out / "config.yaml")
    assert isinstance(cfg, Config) and cfg.compensation.methods == ("none", "linear", "nonlinear", "rigid")
    wins = read_csv(out / "windows.csv")
    assert [w["segment"] for w in wins] == ["still"] * STILL + ["spin"] * SPIN
    assert float(wins[-1]["omega_norm_rad_s"]) == pytest.approx(7.0, rel=1e-6)


def test_existing_output_needs_force(spin_log, tmp_path):
    out = tmp_path / "o"
    assert run("compensate", spin_log, "--out", out, "--methods", "none")[0] == 0
    before = (out / "density.csv").read_text()
    code, _, err = run("compensate", spin_log, "--out", out, "--methods", "none,linear")
    assert code == 3 and "exists already" in err and "--force" in err
    assert len(err.strip().splitlines()) == 1
    assert (out / "density.csv").read_text() == before  # untouched
    code, _, err = run("compensate", spin_log, "--out", out, "--methods", "none,linear", "--force")
    assert code == 0, err
    assert {r["method"] for r in read_csv(out / "density.csv")} == {"none", "linear"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]  # no temporary left
    mine = tmp_path / "mine"  # --force never deletes a folder evproc did not write
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    code, _, err = run("compensate", spin_log, "--out", mine, "--methods", "none", "--force")
    assert code == 3 and "is a folder that evproc did not write" in err and len(err.strip().splitlines()) == 1
    assert (mine / "notes.txt").read_text() == "keep" and sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


def test_force_never_overwrites_the_input(spin_log, tmp_path):
    import shutil

    log = tmp_path / "in.mcap"
    shutil.copy(spin_log, log)
    data = log.read_bytes()
    for command, out in (("compensate", log), ("detect", log), ("detect", tmp_path)):
        args = ["--methods", "none"] if command == "compensate" else []
        code, _, err = run(command, log, "--out", out, *args, "--force")
        assert code == 3 and "input" in err and "not overwritten" in err, (command, err)
        assert len(err.strip().splitlines()) == 1
    assert log.read_bytes() == data


def test_without_imu_runs_none_and_says_what_it_skipped(tmp_path):
    log = write_spin_log(tmp_path / "noimu.mcap", imu=False, events_per_window=300)
    code, _, err = run("compensate", log, "--out", tmp_path / "out")
    assert code == 0, err
    assert "skipped method linear: no IMU stream" in err and "skipped method rigid" in err
    assert {r["method"] for r in read_csv(tmp_path / "out" / "density.csv")} == {"none"}
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary["skipped_methods"]) == {"linear", "nonlinear", "rigid"}
    from evproc.config import load_yaml  # its config.yaml keeps the methods asked for, not `none`

    assert load_yaml(tmp_path / "out" / "config.yaml").compensation.methods == ("none", "linear", "nonlinear", "rigid")
    # segments still come from the log
    assert {r["segment"] for r in read_csv(tmp_path / "out" / "density_table.csv")} == {"still", "spin", "all"}


def test_imu_gap_windows_are_reported(tmp_path):
    log = write_spin_log(tmp_path / "gap.mcap", imu_gap_ms=(41.5, 58.5), events_per_window=300)
    code, _, err = run("compensate", log, "--out", tmp_path / "out", "--methods", "none,linear")
    assert code == 0, err
    assert "skipped 2 of 7 windows: IMU gap > 10 ms" in err
    windows = {int(r["window"]) for r in read_csv(tmp_path / "out" / "density.csv")}
    assert windows == {0, 1, 2, 3, 6}
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["pipeline"]["windows_skipped_imu_gap"] == 2


def test_imu_samples_and_poses_out_of_stamp_order_are_dropped_and_said(tmp_path, monkeypatch):
    """IMU messages and poses logged in their place but header-stamped at or before the one before
    (a duplicate, one from a second clock 35 ms back) are dropped and counted, once each in the
    summary: the densities are those of the log without them. Before, the stale zero-rate
    duplicate was averaged into window 4's mean rate (linear density 1.107 for 1.195) and the one
    stamped back made windows 2 and 5 IMU gaps (`skipped 2 of 7 windows`), with nothing said of
    the stamps."""
    import dataclasses

    import numpy as np

    from evproc.io import messages
    from evproc.io.writer import LogWriter
    from tests.test_pipeline import MS, T0

    clean = write_spin_log(tmp_path / "clean.mcap", events_per_window=300)
    imu_stamps = {T0 + 45 * MS: T0 + 44 * MS, T0 + 55 * MS: T0 + 20 * MS}  # log time -> header stamp
    pose_stamps = {T0 + 25 * MS: T0 + 20 * MS, T0 + 45 * MS: T0 + 5 * MS}
    write_imu, write_odometry = LogWriter.write_imu, LogWriter.write_odometry

    def restamped_imu(self, topic, s):
        if s.t_ns not in imu_stamps:
            return write_imu(self, topic, s)
        stale = dataclasses.replace(s, t_ns=imu_stamps[s.t_ns], omega_imu=np.zeros(3))  # and a stale rate
        self.write_message(topic, "sensor_msgs/msg/Imu", messages.imu_to_msg(self.store, stale), s.t_ns)

    def restamped_odometry(self, topic, o, frame_id="world", child_frame_id="base_link"):
        if o.t_ns not in pose_stamps:
            return write_odometry(self, topic, o, frame_id, child_frame_id)
        restamped = dataclasses.replace(o, t_ns=pose_stamps[o.t_ns])
        msg = messages.odometry_to_msg(self.store, restamped, frame_id, child_frame_id)
        self.write_message(topic, "nav_msgs/msg/Odometry", msg, o.t_ns)

    monkeypatch.setattr(LogWriter, "write_imu", restamped_imu)
    monkeypatch.setattr(LogWriter, "write_odometry", restamped_odometry)
    log = write_spin_log(tmp_path / "restamped.mcap", events_per_window=300)
    monkeypatch.undo()
    for name, path in (("clean", clean), ("restamped", log)):
        code, _, err = run("compensate", path, "--out", tmp_path / name, "--methods", "none,linear,rigid")
        assert code == 0, err
    assert "IMU gap" not in err
    assert read_csv(tmp_path / "restamped" / "density.csv") == read_csv(tmp_path / "clean" / "density.csv")
    summary = json.loads((tmp_path / "restamped" / "summary.json").read_text())
    assert summary["sync"]["imu_samples_out_of_order"] == 2 and summary["sync"]["poses_out_of_order"] == 2
    assert err.count("2 IMU samples with a duplicate or backward stamp dropped") == 1
    assert err.count("2 poses with a duplicate or backward stamp dropped") == 1


def test_options_and_config_file_are_resolved(spin_log, tmp_path):
    conf = tmp_path / "c.yaml"
    conf.write_text("compensation:\n  window_ms: 20.0\n  eta: 0.5\n")
    out = tmp_path / "out"
    code, _, err = run("compensate", spin_log, "--out", out, "--config", conf, "--gamma", "0",
                       "--imu-mode", "integrate", "--methods", "nonlinear,none")
    assert code == 0, err
    cfg = load_yaml(out / "config.yaml").compensation
    assert (cfg.window_ms, cfg.eta, cfg.gamma, cfg.imu_mode, cfg.methods) == (20.0, 0.5, 0.0, "integrate",
                                                                               ("nonlinear", "none"))
    rows = read_csv(out / "density.csv")
    assert len({r["window"] for r in rows}) == 4  # 70 ms in 20 ms windows
    out2 = tmp_path / "batch"
    assert run("compensate", spin_log, "--out", out2, "--batch-events", "5000", "--methods", "none")[0] == 0
    assert [int(r["events"]) + 0 for r in read_csv(out2 / "windows.csv")][:2] == [5000, 5000]


@pytest.mark.parametrize(
    ("args", "code", "words"),
    [
        (["--methods", "none,magic"], 2, "unknown method"),
        (["--window-ms", "5", "--batch-events", "100"], 2, "not both"),
        (["--window-ms", "0"], 2, "--window-ms must be in [0.1, 2000]"),
        (["--window-ms", "9000"], 2, "--window-ms must be in [0.1, 2000]"),
        (["--batch-events", "1"], 2, "--batch-events must be in [100, 2000000]"),
        (["--gamma", "-1"], 2, "--gamma"),
        (["--imu-to-camera", "sideways"], 2, "imu-to-camera"),
        (["--config", "/nonexistent/c.yaml"], 3, "cannot read configuration"),
    ],
)
def test_bad_options_are_one_line_errors(spin_log, tmp_path, args, code, words):
    got, _, err = run("compensate", spin_log, "--out", tmp_path / "out", *args)
    assert got == code and words in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_bad_logs_are_one_line_errors(tmp_path):
    code, _, err = run("compensate", tmp_path / "missing.mcap", "--out", tmp_path / "o1")
    assert code == 3 and len(err.strip().splitlines()) == 1
    notf = write_spin_log(tmp_path / "notf.mcap", tf=False, events_per_window=200)
    code, _, err = run("compensate", notf, "--out", tmp_path / "o2")
    assert code == 3 and "--imu-to-camera" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o2").exists()
    code, _, err = run("compensate", notf, "--out", tmp_path / "o3", "--imu-to-camera", "identity")
    assert code == 0, err
    assert "no transform" in err  # rigid and depth lack their transforms: said, not silent
    code, _, err = run("compensate", notf, "--out", tmp_path / "o4", "--static-only", "--imu-to-camera", "identity")
    assert code == 3 and "labels" in err


def test_a_full_disk_while_opening_the_outputs_is_a_one_line_error_and_leaves_nothing(spin_log, tmp_path, monkeypatch):
    from evproc.cli import common

    full_disk_on(monkeypatch, common, "windows.csv")
    out = tmp_path / "out"
    code, _, err = run("compensate", spin_log, "--out", out)
    check_full_disk_left_nothing(code, err, out, tmp_path)
