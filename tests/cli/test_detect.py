"""`evproc detect` end to end on a small synthetic log with a moving ball: files, columns, values,
metrics, logs without ground truth or IMU, errors, --force, and the planner reading tracks.csv."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from evproc.config import Config, load_yaml
from tests.cli.run import check_full_disk_left_nothing, full_disk_on, run
from tests.test_detect_pipeline import N_WIN, K, ball_cam, ball_world, write_ball_log

DETECTION_COLUMNS = ["t_ns", "window", "det_id", "track_id", "cx_px", "cy_px", "width_px", "height_px",
                     "angle_deg", "area_px", "depth_m", "x_c_m", "y_c_m", "z_c_m", "x_w_m", "y_w_m", "z_w_m", "source"]
PLANNER_COLUMNS = ["t_ns", "track_id", "x_w_m", "y_w_m", "z_w_m", "vx_w_m_s", "vy_w_m_s", "vz_w_m_s",
                   "radius_m", "ttc_s", "miss_distance_m", "collision"]


@pytest.fixture(scope="module")
def ball_log(tmp_path_factory) -> Path:
    return write_ball_log(tmp_path_factory.mktemp("cli_det") / "ball.mcap")


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_writes_detections_tracks_tum_metrics(ball_log, tmp_path):
    out = tmp_path / "out"
    code, stdout, err = run("detect", ball_log, "--out", out)
    assert code == 0, err
    assert {p.name for p in out.iterdir()} == {"detections.csv", "tracks.csv", "tracks", "config.yaml",
                                               "summary.json", "metrics.json"}
    with open(out / "detections.csv", newline="") as f:
        assert next(csv.reader(f)) == DETECTION_COLUMNS
    dets = read_csv(out / "detections.csv")
    assert len(dets) == N_WIN  # one per window, nothing on the static texture
    for d in dets[1:]:
        t = int(d["t_ns"])  # the window's end
        c = ball_cam(t)
        assert abs(float(d["cx_px"]) - (K[0, 2] + K[0, 0] * c[0] / c[2])) < 12
        assert abs(float(d["cy_px"]) - K[1, 2]) < 12
        assert float(d["depth_m"]) == pytest.approx(3.85, abs=0.3)  # the ball's front
        p = np.array([float(d[k]) for k in ("x_w_m", "y_w_m", "z_w_m")])
        assert np.linalg.norm(p - ball_world(t)) < 0.3
        assert d["track_id"] == "1"
    assert {d["source"] for d in dets} == {"events"}  # no depth cue by default
    tracks = read_csv(out / "tracks.csv")
    assert set(PLANNER_COLUMNS) <= set(tracks[0]) and {r["track_id"] for r in tracks} == {"1"}
    assert len(tracks) == N_WIN - 1  # confirmed at the second hit
    assert all(r["collision"] in ("0", "1") for r in tracks)
    tum = (out / "tracks" / "track_1.tum").read_text().splitlines()
    assert len(tum) == N_WIN - 1
    t_s, x, _, _, *q = tum[-1].split()
    assert q == ["0", "0", "0", "1"] and float(t_s) == pytest.approx(int(tracks[-1]["t_ns"]) * 1e-9)
    assert float(x) == pytest.approx(float(tracks[-1]["x_w_m"]), abs=1e-5)
    m = json.loads((out / "metrics.json").read_text())
    assert {"event", "object", "position_error_m", "speed_error_m_s", "first_detection_range_m",
            "windows"} <= set(m)
    assert set(m["event"]) >= {"precision", "recall", "f1"}
    assert set(m["object"]) >= {"precision", "recall", "false_per_s"}
    assert set(m["position_error_m"]) >= {"median", "p90"} and "median" in m["speed_error_m_s"]
    assert m["object"]["precision"] == 1.0 and m["object"]["false_per_s"] == 0.0
    assert m["position_error_m"]["median"] < 0.3 and m["windows"] == N_WIN
    s = json.loads((out / "summary.json").read_text())
    assert s["detection"]["tracks_born"] == 1 and s["detection"]["windows_without_depth"] == 0
    assert s["method"] == "nonlinear" and s["threshold"] == "adaptive" and "reader" in s
    cfg = load_yaml(out / "config.yaml")
    assert isinstance(cfg, Config) and cfg.compensation.methods == ("nonlinear",)
    assert "1 tracks born" in err and "object P/R 1.00" in stdout


def test_planner_reads_the_tracks(ball_log, tmp_path):
    out = tmp_path / "out"
    assert run("detect", ball_log, "--out", out, "--method", "none", "--threshold", "fixed")[0] == 0
    code, _, err = run("plan", ball_log, "--tracks", out / "tracks.csv", "--no-figures")
    assert code == 0, err
    assert len(read_csv(out / "commands.csv")) > 0


def test_log_without_ground_truth_or_depth(tmp_path):
    log = write_ball_log(tmp_path / "bare.mcap", labels=False, depth=False)
    out = tmp_path / "out"
    code, _, err = run("detect", log, "--out", out)
    assert code == 0, err
    assert not (out / "metrics.json").exists()
    assert "no ground truth" in err and "no depth stream" in err
    assert "tracks coasted" not in err  # (it said both "no tracks" and "tracks coasted")
    dets = read_csv(out / "detections.csv")
    assert len(dets) >= N_WIN - 1 and all(d["depth_m"] == "" for d in dets)
    assert read_csv(out / "tracks.csv") == []


def test_without_imu_says_which_method_cannot_run(tmp_path):
    log = write_ball_log(tmp_path / "noimu.mcap", imu=False)
    out = tmp_path / "out"
    code, _, err = run("detect", log, "--out", out, "--method", "linear")
    assert code == 0, err
    assert "skipped method linear: no IMU stream" in err
    assert json.loads((out / "summary.json").read_text())["method"] == "none"
    assert len(read_csv(out / "tracks.csv")) > 0
    # its config.yaml keeps the method asked for: rerun on a log with IMU, it runs linear, not none
    from evproc.config import load_yaml

    assert load_yaml(out / "config.yaml").compensation.methods == ("linear",)
    again = tmp_path / "again"
    code, _, err = run("detect", write_ball_log(tmp_path / "imu.mcap"), "--config", out / "config.yaml", "--out", again)
    assert code == 0, err
    assert json.loads((again / "summary.json").read_text())["method"] == "linear"


SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "event_camera_py"


@pytest.mark.skipif(not SHARED.exists(), reason="shared recordings not present")
@pytest.mark.parametrize(
    ("name", "size", "events", "windows"),
    [("test_events_1.bag", (640, 480), 218_291 + 125_183, 208), ("test_events_2", (346, 260), 360_223 + 211_043, 100)],
)
def test_real_recordings_without_imu_or_depth(tmp_path, name, size, events, windows):
    """Real event-only recordings (a ROS 1 bag of evt3 packets, a ROS 2 bag of libcaer_cmp ones) with
    a calibration file: every event in the windows (upstream's counts), `none` since there is no
    IMU, 2D detections inside the image, no 3D, no tracks, no metrics, each said."""
    w, h = size
    cam = tmp_path / "camera.yaml"
    cam.write_text(f"width: {w}\nheight: {h}\nK: [{0.8 * w}, 0, {w / 2}, 0, {0.8 * w}, {h / 2}, 0, 0, 1]\nD: [0, 0, 0, 0]\n")
    out = tmp_path / "out"
    code, _, err = run("detect", SHARED / name, "--camera", cam, "--out", out)
    assert code == 0, err
    assert "skipped method nonlinear: no IMU stream" in err and "no depth stream" in err and "no ground truth" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "none"
    assert summary["pipeline"]["events"] == events and summary["pipeline"]["windows"] == windows
    dets = read_csv(out / "detections.csv")
    assert all(0 <= float(d["cx_px"]) < w and 0 <= float(d["cy_px"]) < h and d["depth_m"] == "" and d["x_w_m"] == ""
               for d in dets)
    assert summary["detection"]["detections"] == len(dets)
    assert read_csv(out / "tracks.csv") == [] and not (out / "metrics.json").exists()


def test_the_config_yaml_written_reproduces_the_run(ball_log, tmp_path):
    """`--config <out>/config.yaml` alone reruns the run, its method too (`--method` defaulted to
    nonlinear, which the config then lost to: review)."""
    a, b = tmp_path / "a", tmp_path / "b"
    code, _, err = run("detect", ball_log, "--method", "none", "--threshold", "falanga", "--out", a)
    assert code == 0, err
    code, _, err = run("detect", ball_log, "--config", a / "config.yaml", "--out", b)
    assert code == 0, err
    assert json.loads((b / "summary.json").read_text())["method"] == "none"
    for name in ("detections.csv", "tracks.csv", "metrics.json", "config.yaml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_existing_output_needs_force(ball_log, tmp_path):
    out = tmp_path / "o"
    assert run("detect", ball_log, "--out", out)[0] == 0
    before = (out / "detections.csv").read_text()
    code, _, err = run("detect", ball_log, "--out", out)
    assert code == 3 and "--force" in err and len(err.strip().splitlines()) == 1
    assert (out / "detections.csv").read_text() == before
    assert run("detect", ball_log, "--out", out, "--force", "--threshold", "falanga")[0] == 0
    assert json.loads((out / "summary.json").read_text())["threshold"] == "falanga"


@pytest.mark.parametrize(
    ("args", "code", "words"),
    [
        (["--method", "magic"], 2, "magic"),
        (["--threshold", "otsu"], 2, "otsu"),
        (["--window-ms", "5", "--batch-events", "100"], 2, "not both"),
        (["--batch-events", "0"], 2, "--batch-events must be in [100, 2000000]"),
        (["--batch-events", "100000000"], 2, "--batch-events must be in [100, 2000000]"),
        (["--window-ms", "0.0001"], 2, "--window-ms must be in [0.1, 2000]"),
        (["--config", "/nonexistent/c.yaml"], 3, "cannot read configuration"),
    ],
)
def test_bad_options_are_one_line_errors(ball_log, tmp_path, args, code, words):
    got, _, err = run("detect", ball_log, "--out", tmp_path / "out", *args)
    assert got == code and words in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_a_fifo_as_log_is_refused_not_waited_on(tmp_path):
    """Opening a FIFO for reading blocks until a writer comes: it hung until killed."""
    import os

    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    code, _, err = run("detect", fifo, "--out", tmp_path / "out")
    assert code == 3 and "not a regular file" in err and len(err.strip().splitlines()) == 1


def test_bad_logs_are_one_line_errors(tmp_path):
    code, _, err = run("detect", tmp_path / "missing.mcap", "--out", tmp_path / "o1")
    assert code == 3 and len(err.strip().splitlines()) == 1
    from evproc.io.writer import LogWriter

    with LogWriter(tmp_path / "empty.mcap", "mcap") as w:  # no events, no CameraInfo
        w.write_imu("/dvs/imu", __import__("evproc.types", fromlist=["ImuSample"]).ImuSample(
            1, "imu", np.zeros(3), np.zeros(3)))
    code, _, err = run("detect", tmp_path / "empty.mcap", "--out", tmp_path / "o2")
    assert code == 3 and "no events stream" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o2").exists()


def test_depth_cue_adds_detections_on_the_ball(ball_log, tmp_path):
    """The ball crosses 40 px of a 15 m wall per 50 ms: in the depth frames its pixels came ~11 m
    closer, so the cue (baseline ≥ 50 ms, from the sixth depth frame on) finds it too."""
    out = tmp_path / "cue"
    code, _, err = run("detect", ball_log, "--depth-cue", "--out", out)
    assert code == 0, err
    dets = read_csv(out / "detections.csv")
    cue = [d for d in dets if d["source"] == "depth"]
    assert 1 <= len(cue) <= 4
    for d in cue:
        assert int(d["t_ns"]) >= int(dets[0]["t_ns"]) + 40 * 1_000_000
        p = np.array([float(d[k]) for k in ("x_w_m", "y_w_m", "z_w_m")])
        assert np.linalg.norm(p - ball_world(int(d["t_ns"]))) < 0.3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["detection"]["detections_depth_cue"] == len(cue)
    assert summary["detection"]["depth_cue_frames"] >= 3
    assert load_yaml(out / "config.yaml").detection.depth_cue.enabled is True
    tracks = read_csv(out / "tracks.csv")
    assert {r["track_id"] for r in tracks} == {"1"}  # merged with the event detections, one track


def _shared_runs(log: Path, outs: list[Path], **options):
    from evproc.cli.detect import detect, detect_settings

    runs = []
    for k, out in enumerate(outs):
        argv = [str(log), "--out", str(out), *(a for kv in options.items() for a in (f"--{kv[0]}", kv[1][k]))]
        params = dict(detect.make_context("detect", argv).params)
        params.pop("force")
        runs.append(detect_settings(**params))
    return runs


def test_shared_runs_write_what_separate_runs_write_and_a_failing_output_fails_alone(ball_log, tmp_path, monkeypatch):
    from evproc.cli import detect as detect_cli

    outs = [tmp_path / f"r{k}" for k in range(4)]
    one = str(_no_reader_process(tmp_path))  # reading here, as on a Dask worker: the log's counters per read
    runs = _shared_runs(ball_log, outs, method=["none", "nonlinear", "nonlinear", "linear"],
                        **{"window-ms": ["10", "10", "5", "10"], "config": [one] * 4})
    real_add = detect_cli._DetectOutput.add

    def add(self, res):  # the linear run's rows cannot be written (a full disk, say)
        if self.out == outs[3]:
            raise OSError(28, "No space left on device")
        real_add(self, res)

    monkeypatch.setattr(detect_cli._DetectOutput, "add", add)
    results = detect_cli.run_detect_shared(ball_log, runs)
    from evproc.errors import OutputError

    err = results[3][0]  # one line naming the problem, nothing half-written
    assert isinstance(err, OutputError) and "No space left" in str(err) and not outs[3].exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left
    monkeypatch.setattr(detect_cli._DetectOutput, "add", real_add)
    for k in range(3):
        summary, err_lines, out_lines, seconds = results[k]
        assert isinstance(summary, dict) and seconds > 0
        assert summary.get("read_shared_by") == (3 if k < 2 else None)  # with the failed one; 5 ms: its own read
        assert out_lines[-1].startswith(f"wrote {outs[k]}/")
        alone = tmp_path / f"alone{k}"
        code, _, err = run("detect", ball_log, "--out", alone, "--method", runs[k][1],
                           "--window-ms", ["10", "10", "5"][k], "--config", _no_reader_process(tmp_path))
        assert code == 0, err
        for name in ("detections.csv", "tracks.csv", "metrics.json", "config.yaml"):
            assert (outs[k] / name).read_bytes() == (alone / name).read_bytes(), name
        mine, theirs = (json.loads((d / "summary.json").read_text()) for d in (outs[k], alone))
        for key in ("reader", "sync", "pipeline", "detection"):  # counters of its own read, not summed
            assert mine[key] == theirs[key], key


def _no_reader_process(tmp_path: Path) -> Path:
    cfg = tmp_path / "one_process.yaml"
    cfg.write_text("compensation:\n  read_ahead_process: false\n")
    return cfg


def test_a_full_disk_while_opening_the_outputs_is_a_one_line_error_and_leaves_nothing(ball_log, tmp_path, monkeypatch):
    from evproc.cli import common

    full_disk_on(monkeypatch, common, "tracks.csv")
    out = tmp_path / "out"
    code, _, err = run("detect", ball_log, "--out", out)
    check_full_disk_left_nothing(code, err, out, tmp_path)


def test_in_shared_runs_an_output_that_cannot_be_opened_fails_its_run_only(ball_log, tmp_path, monkeypatch):
    from evproc.cli import common
    from evproc.cli import detect as detect_cli

    outs = [tmp_path / f"r{k}" for k in range(3)]
    runs = _shared_runs(ball_log, outs, method=["none", "linear", "nonlinear"])
    full_disk_on(monkeypatch, common, "tracks.csv", outs[1])
    results = detect_cli.run_detect_shared(ball_log, runs)
    assert "No space left" in str(results[1][0]) and not outs[1].exists()
    assert [isinstance(r[0], dict) for r in results] == [True, False, True]
    assert all((o / "detections.csv").exists() for o in (outs[0], outs[2]))


def test_the_console_script_with_the_depth_cue_equals_one_process(ball_log, tmp_path):
    """The default path of `evproc detect --depth-cue` (the console script in a process of its own:
    a reader process started before the log is opened, the cue's frames compared in both
    processes) writes the files of one process reading and comparing alone, byte for byte."""
    import subprocess
    import sys

    console = "from evproc.cli.main import console_main; console_main()"
    two = tmp_path / "two"
    got = subprocess.run([sys.executable, "-c", console, "detect", str(ball_log), "--depth-cue", "--out", str(two)],
                         capture_output=True, text=True, timeout=120)  # (a process that never ends fails)
    assert got.returncode == 0, got.stderr
    one = tmp_path / "one"
    code, _, err = run("detect", ball_log, "--depth-cue", "--out", one, "--config", _no_reader_process(tmp_path))
    assert code == 0, err
    for name in ("detections.csv", "tracks.csv", "metrics.json"):
        assert (two / name).read_bytes() == (one / name).read_bytes(), name
    s_two, s_one = (json.loads((d / "summary.json").read_text()) for d in (two, one))
    assert s_two["reader_process"] and not s_one["reader_process"]
    in_reader = s_two["detection"].pop("depth_cue_frames_in_reader")
    assert s_one["detection"].pop("depth_cue_frames_in_reader") == 0
    assert 0 < in_reader < s_one["detection"]["depth_cue_frames"]  # the cue's work split over both processes
    assert s_two["detection"] == s_one["detection"] and s_one["detection"]["depth_cue_frames"] > 0
    assert s_one["detection"]["detections_depth_cue"] > 0


def test_a_loop_of_symbolic_links_is_one_line_exit_3(ball_log, tmp_path):
    """A loop of symbolic links as the log, the output or the camera file was an internal error
    (pathlib's RuntimeError from resolve(), exit 1), and `info` called it "no such file"
    (black-box test). Each is now one line naming the link, exit 3, and nothing is written."""
    loop = tmp_path / "loop1"
    loop.symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(loop)
    out = tmp_path / "out"
    for args in (("detect", loop, "--out", out), ("compensate", loop, "--out", out), ("info", loop),
                 ("detect", ball_log, "--out", loop), ("detect", ball_log, "--out", loop, "--force"),
                 ("detect", ball_log, "--camera", loop, "--out", out)):
        code, _, err = run(*args)
        assert code == 3, (args, err)
        assert err.count("\n") == 1 and "loop1: is a symbolic link that cannot be followed" in err, (args, err)
        assert "internal error" not in err and not out.exists()


def test_a_damaged_first_chunk_is_said_once_and_the_error_says_why(ball_log, tmp_path, caplog):
    """50 bytes flipped in the first MCAP chunk (it holds the CameraInfo): each pass over other
    topics (calibration, transforms, events) said the same damage again, and the run then failed
    on "no CameraInfo" without the cause (black-box test). Now: one warning, and the error says
    the CameraInfo was in the damaged part."""
    data = bytearray(ball_log.read_bytes())
    for i in range(200, 250):
        data[i] ^= 0xFF
    bad = tmp_path / "cs.mcap"
    bad.write_bytes(bytes(data))
    code, _, err = run("detect", bad, "--out", tmp_path / "o")
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert code == 3 and not (tmp_path / "o").exists()
    assert len(warnings) == 1 and "damaged chunk" in warnings[0], warnings
    assert err.count("\n") == 1 and "no CameraInfo for the event camera, its message on" in err
    assert "damaged part" in err
