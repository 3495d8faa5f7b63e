"""tools/compare_detection.py: the across-logs table on known figures."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"


@pytest.fixture(scope="module")
def compare():
    spec = importlib.util.spec_from_file_location("compare_detection", TOOLS / "compare_detection.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop("compare_detection", None)


def _row(log, threshold, recall, fps, pos=None, warn=None, first=None):
    return {"log": log, "method": "nonlinear", "threshold": threshold,
            "near": {} if recall is None else {"precision": 1.0, "recall": recall},
            "object": {"false_per_s": fps}, "pos_err": pos, "warning_s": warn, "first_range": first}


def test_scenario_of(compare):
    assert compare.scenario_of("ball_s102.mcap") == "ball"
    assert compare.scenario_of("aggressive-ball_s7.mcap") == "aggressive-ball"
    assert compare.scenario_of("datasets/static_s0") == "static"
    assert compare.scenario_of("my_log.mcap") == "my_log"
    assert compare.scenario_of("static_s0_60s.mcap") == "static_s0_60s"
    assert compare.scenario_of("_s1.mcap") == "_s1" and compare.scenario_of("ball_s\u00b2.mcap") == "ball_s\u00b2"
    assert compare.seed_of("datasets/ball_s102.mcap") == 102 and compare.seed_of("my_log.mcap") is None


def test_across_logs_says_over_how_many_logs_a_cell_is(compare):
    """A missing or NaN value (numpy's too) is left out and the cell says over how many logs."""
    import numpy as np

    rows = [_row("a/ball_s1.mcap", "fixed", 0.1, 0.5, np.float32("nan"), 1.0),
            _row("b/ball_s1.mcap", "fixed", 0.3, None, 0.2, None)]  # the same name, another log
    line = [ln for ln in compare.across_logs(rows).splitlines() if ln.startswith("| ball")]
    assert line == ["| ball | nonlinear | fixed | 2 | 1.00 (1.00–1.00) | 0.20 (0.10–0.30) | 0.50 (0.50–0.50) [1 of 2] "
                    "| 1 of 2 | 0.20 [1 of 2] | 1.00 [1 of 2] | – |"]


def test_across_logs(compare):
    rows = [_row("ball_s1.mcap", "fixed", 0.1, 0.5, 0.2, 0.3, 2.0),
            _row("ball_s2.mcap", "fixed", 0.3, 0.7, 0.1, 0.1, 3.0),
            _row("ball_s3.mcap", "fixed", 0.2, 0.3, 0.4, None, 5.0),
            _row("static_s1.mcap", "fixed", None, 0.9),
            _row("static_s2.mcap", "fixed", None, 0.1),
            _row("aggressive-ball_s1.mcap", "fixed", 0.5, 0.0)]  # one log: no row
    text = compare.across_logs(rows)
    lines = [ln for ln in text.splitlines() if ln.startswith("| ") and "nonlinear" in ln]
    assert lines == [
        "| ball | nonlinear | fixed | 3 | 1.00 (1.00–1.00) | 0.20 (0.10–0.30) | 0.50 (0.30–0.70) | 2 of 3 | 0.20 "
        "| 0.10 [2 of 3] | 3.0 |",
        "| static | nonlinear | fixed | 2 | – | – | 0.50 (0.10–0.90) | 1 of 2 | – | – | – |",
    ]
    assert compare.across_logs(rows[-1:]) == ""


def test_bad_input_is_one_line_and_writes_nothing(compare, tmp_path, capsys):
    """A missing log: usage error (2) naming it; `--out` on a log: one line (1), the log kept; a
    report replaces an older one whole."""
    with pytest.raises(SystemExit) as e:
        compare.main([str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "r.md")])
    assert e.value.code == 2 and "missing.mcap: no such file or folder" in capsys.readouterr().err
    log = tmp_path / "log.mcap"
    log.write_bytes(b"not read")
    with pytest.raises(SystemExit) as e:
        compare.main([str(log), "--out", str(log)])
    assert "log.mcap" in str(e.value.code) and "\n" not in str(e.value.code) and log.read_bytes() == b"not read"
    assert not (tmp_path / "r.md").exists()
    report = tmp_path / "r.md"
    report.write_text("old")
    compare.write_report(report, "new")
    assert report.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.mcap", "r.md"]  # no temporary left
