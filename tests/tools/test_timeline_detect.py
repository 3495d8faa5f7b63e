"""tools/timeline_detect.py on the synthetic ball log: its marks, in order, with the window count."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "timeline_detect.py"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the reader process forks")
def test_timeline_of_a_detect_run(tmp_path):
    from tests.test_detect_pipeline import N_WIN, write_ball_log

    log = write_ball_log(tmp_path / "ball.mcap")
    got = subprocess.run([sys.executable, str(TOOL), "detect", str(log), "--out", str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=120)
    assert got.returncode == 0, got.stderr
    marks = re.findall(r"^ +([0-9.]+) ms  (.+)$", got.stderr, re.M)
    names = [n for _, n in marks]
    assert names[:4] == ["evproc imported", "early reader forked", "first window asked for", "first window received"]
    assert names[4].startswith(f"last window received ({N_WIN} windows;") and names[5] == "command done (exit 0)"
    times = [float(t) for t, _ in marks]
    assert times == sorted(times)
    assert (tmp_path / "out" / "detections.csv").is_file()
