"""Smoke and error tests of `evproc info` and `evproc export` (exit codes, outputs, one-line errors)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.cli.run import run
from tests.synthetic_logs import HEIGHT, WIDTH, make_content, write_with_evproc, write_with_rosbags


@pytest.fixture(scope="module")
def content():
    return make_content(seed=1, messages_n=4, per_message=30)


@pytest.fixture(scope="module")
def logs(tmp_path_factory, content):
    d = tmp_path_factory.mktemp("cli")
    return {
        "mcap": write_with_evproc(d / "a.mcap", "mcap", content),
        "rosbag1": write_with_rosbags(d / "b.bag", "rosbag1", content),
        "rosbag2": write_with_rosbags(d / "c_bag", "rosbag2-sqlite3", content),
    }


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1", "rosbag2"])
def test_info_json(logs, content, fmt):
    code, out, err = run("info", logs[fmt], "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["format"] == fmt
    assert s["events"]["count"] == len(content.all_events)
    assert (s["events"]["width"], s["events"]["height"]) == (WIDTH, HEIGHT)
    assert s["events"]["triggers"] == 0
    assert s["camera"]["width"] == WIDTH and s["camera"]["fx"] == pytest.approx(255.5)
    assert s["streams"]["events"] == "/dvs/events"
    topics = {t["name"]: t for t in s["topics"]}
    assert topics["/dvs/events"]["type"] == "dvs_msgs/msg/EventArray"
    assert topics["/dvs/events"]["count"] == len(content.events)
    assert s["end_ns"] >= s["start_ns"] and s["duration_s"] == pytest.approx((s["end_ns"] - s["start_ns"]) / 1e9)
    assert s["events"]["rate_ev_s"] == pytest.approx(len(content.all_events) / s["duration_s"])


def test_info_text(logs):
    code, out, _ = run("info", logs["rosbag1"])
    assert code == 0
    assert "dvs_msgs/msg/EventArray" in out and f"{WIDTH}x{HEIGHT}" in out and "/dvs/imu" in out


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1", "rosbag2"])
def test_export_npz_and_txt(logs, content, tmp_path, fmt):
    want = content.all_events
    code, _, err = run("export", logs[fmt], "--out", tmp_path / "e.npz")
    assert code == 0, err
    data = np.load(tmp_path / "e.npz")
    assert {k: data[k].dtype for k in data} == {"t_ns": np.int64, "x": np.uint16, "y": np.uint16, "p": np.int8}
    for name in ("t_ns", "x", "y", "p"):
        np.testing.assert_array_equal(data[name], getattr(want, name))
    code, _, err = run("export", logs[fmt], "--out", tmp_path / "e.txt")
    assert code == 0, err
    lines = (tmp_path / "e.txt").read_text().splitlines()
    assert len(lines) == len(want)
    t0 = int(want.t_ns[0])
    assert lines[0] == f"{t0 // 10**9}.{t0 % 10**9:09d} {want.x[0]} {want.y[0]} {int(want.p[0] > 0)}"


def test_export_refuses_to_clobber(logs, tmp_path):
    out = tmp_path / "e.npz"
    out.write_bytes(b"precious")
    code, _, err = run("export", logs["mcap"], "--out", out)
    assert code == 3 and "exists already" in err and out.read_bytes() == b"precious"
    code, _, _ = run("export", logs["mcap"], "--out", out, "--force")
    assert code == 0 and out.read_bytes() != b"precious"


def test_export_relative_is_for_txt_only(logs, tmp_path):
    code, _, err = run("export", logs["mcap"], "--out", tmp_path / "e.npz", "--relative")
    assert code == 2 and "--relative is for .txt" in err and not (tmp_path / "e.npz").exists()


def _file(name: str, data: bytes):
    def make(p):
        (p / name).write_bytes(data)
        return p / name

    return make


def _folder(p):
    (p / "folder").mkdir()
    return p / "folder"


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p / "missing.bag", "no such file"),
        (_file("empty.mcap", b""), "file is empty"),
        (_file("noise.bag", np.random.default_rng(0).bytes(4096)), "unknown file signature"),
        (_file("fake.mcap", b"\x89MCAP0\r\n" + b"\x00" * 64), "not a readable MCAP file"),
        (_file("fake.bag", b"#ROSBAG V2.0\n" + b"\x01" * 64), "not a readable ROS 1 bag"),
        (_folder, "not a ROS 2 bag"),
    ],
)
def test_bad_input_one_line_exit_3(tmp_path, make, message):
    path = make(tmp_path)
    code, out, err = run("info", path)
    assert code == 3
    assert err.count("\n") == 1 and err.startswith(f"evproc: error: {path}: ") and message in err
    assert "Traceback" not in err and out == ""


def test_usage_error_exit_2(logs, tmp_path):
    code, _, err = run("export", logs["mcap"], "--out", tmp_path / "e.csv")
    assert code == 2 and "must end in .npz or .txt" in err
    code, _, _ = run("info")
    assert code == 2


def test_missing_stream_override(logs):
    code, _, err = run("info", logs["mcap"], "--events-topic", "/nope")
    assert code == 3 and "/nope" in err


def test_cli_starts_without_heavy_modules(logs):
    """`evproc --help` and `evproc info` must not import pandas, matplotlib or OpenCV."""
    code = (
        "import sys\n"
        "from tests.cli.run import run\n"
        f"assert run('--help')[0] == 0\n"
        f"assert run('info', {str(logs['mcap'])!r})[0] == 0\n"
        "heavy = [m for m in ('pandas', 'matplotlib', 'cv2') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_console_script_exit_code(tmp_path):
    """The installed entry point maps errors the same way (a real process, real exit code)."""
    proc = subprocess.run(
        [sys.executable, "-m", "evproc.cli.main", "info", str(tmp_path / "nope.mcap")], capture_output=True, text=True
    )
    assert proc.returncode == 3 and proc.stderr.startswith("evproc: error:") and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x89MCAP0\r\n", "nothing after the magic bytes"),
        (b"\x89MCAP0\r\n" + b"\x00" * 64, "no readable record after the magic bytes (64 bytes of damage)"),
        (None, "no summary at its end, and no channel in the records before byte"),  # the log cut in its first chunk
    ],
    ids=["magic-only", "zeros-after-magic", "cut-in-first-chunk"],
)
def test_unreadable_mcap_is_one_line_in_a_real_process(tmp_path, logs, data, message):
    """In a real process the log's warnings reach stderr too (`run` cannot see them): a file with
    nothing readable gives the error line alone, no warning of damage before it."""
    path = tmp_path / "bad.mcap"
    path.write_bytes(data if data is not None else logs["mcap"].read_bytes()[:200])
    proc = subprocess.run([sys.executable, "-m", "evproc.cli.main", "info", str(path)], capture_output=True, text=True)
    assert proc.returncode == 3 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith(f"evproc: error: {path}: not a readable MCAP file: ")
    assert message in proc.stderr


def test_cut_mcap_warns_once_in_a_real_process(tmp_path, logs):
    """A log cut after its first messages is read up to the damage, with one warning line."""
    data = logs["mcap"].read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * 0.8)])
    proc = subprocess.run([sys.executable, "-m", "evproc.cli.main", "info", str(path)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("evproc: WARNING:")]
    assert len(warnings) == 1 and "damaged MCAP file" in warnings[0] and "could not be read" in warnings[0]


def test_damage_is_said_once_by_a_command_in_a_real_process(tmp_path):
    """`detect` on a log cut short: the damage's text is one warning line when it is found; the
    summary at the end refers to it instead of repeating it (it said it twice)."""
    from tests.test_detect_pipeline import write_ball_log

    data = write_ball_log(tmp_path / "ball.mcap").read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * 0.8)])
    proc = subprocess.run([sys.executable, "-m", "evproc.cli.main", "detect", str(path), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("could not be read") == 2, proc.stderr  # the warning, and the summary's reference
    assert proc.stderr.count("damaged MCAP file") == 1, proc.stderr
    assert "damaged log: parts of it could not be read (the warning above)" in proc.stderr


SHARED = __import__("pathlib").Path(__file__).resolve().parents[2].parent / "shared" / "data" / "event_camera_py"


@pytest.mark.skipif(not SHARED.exists(), reason="shared recordings not present")
@pytest.mark.parametrize(
    ("name", "size", "off", "on", "triggers"),
    [("test_events_1.bag", (640, 480), 218_291, 125_183, 4_157), ("test_events_2", (346, 260), 360_223, 211_043, 0)],
)
def test_shared_recordings_info_and_export(tmp_path, name, size, off, on, triggers):
    """Upstream's counts (event_camera_py's tests) through `info` and `export`."""
    code, out, err = run("info", SHARED / name, "--json")
    assert code == 0, err
    ev = json.loads(out)["events"]
    assert (ev["width"], ev["height"]) == size
    assert ev["count"] == off + on and ev["triggers"] == triggers
    code, _, err = run("export", SHARED / name, "--out", tmp_path / "e.npz")
    assert code == 0, err
    data = np.load(tmp_path / "e.npz")
    assert int((data["p"] < 0).sum()) == off and int((data["p"] > 0).sum()) == on
    assert bool(np.all(np.diff(data["t_ns"]) >= 0))
    if triggers:
        assert data["trigger_t_ns"].shape == (triggers,)
        assert sorted(set(data["trigger_polarity"].tolist())) == [-1, 1]
    else:
        assert "trigger_t_ns" not in data


def test_one_library_thread_per_process_unless_told():
    """The entry point sets numpy's BLAS and OpenCV to one thread each before they are imported
    (it imports neither itself), and keeps a value the environment already gives."""
    code = (
        "import os, sys\n"
        "from evproc.cli.main import main\n"
        "assert 'numpy' not in sys.modules and 'cv2' not in sys.modules\n"
        "try:\n"
        "    main(['--version'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "import cv2\n"
        "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'], cv2.getNumThreads())\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                                             "OPENCV_FOR_THREADS_NUM")}
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env={**env, "OMP_NUM_THREADS": "2"}).stdout.split()
    assert out[-3:] == ["1", "2", "1"]
