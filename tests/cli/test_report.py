"""`evproc report`: one run on a small synthetic log (every stage), and its error paths."""

from __future__ import annotations

import re
import struct

import pytest

from tests.cli.run import run
from tests.synthetic_logs import make_content, write_with_evproc


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("report")
    log = write_with_evproc(base / "small.mcap", "mcap", make_content(seed=3, messages_n=40, per_message=400))
    out = base / "rep"
    code, stdout, err = run("report", log, "--out", out, "--plan-seeds", "1")
    assert code == 0, err
    assert "evproc-tmp" not in stdout + err  # the stages' output names no temporary folder
    assert stdout.strip().splitlines()[-1].startswith("wrote ")
    return out


def test_report_has_every_part(report_dir):
    for name in ("index.md", "index.html", "config.yaml", "fig_density.png", "fig_runtime.png", "fig_trajectory.png",
                 "compensate/density.csv", "compensate/density_table.csv", "compensate/summary.json",
                 "plan-bench/metrics.csv", "plan-bench/trajectories_head-on.png", "plan-bench/trajectories_two-balls.png"):
        assert (report_dir / name).exists(), name
    md = (report_dir / "index.md").read_text()
    for heading in ("Ego-motion compensation (Table 1)", "Closed-loop planner benchmark", "Runtime per stage", "UAV motion"):
        assert heading in md
    # every image the markdown references exists
    refs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(refs) >= 6
    for ref in refs:
        assert (report_dir / ref).exists(), ref
        data = (report_dir / ref).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", ref  # a valid PNG
        width, height = struct.unpack(">II", data[16:24])
        assert 300 <= width <= 4000 and 200 <= height <= 4000, (ref, width, height)  # of a sensible size


def test_html_is_self_contained(report_dir):
    html = (report_dir / "index.html").read_text()
    srcs = re.findall(r"src='([^']*)'", html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "http://" not in html and "https://" not in html and "<link" not in html


def test_report_refuses_to_clobber(report_dir):
    before = (report_dir / "index.md").read_text()
    code, _, err = run("report", report_dir.parent / "small.mcap", "--out", report_dir, "--plan-seeds", "0")
    assert code == 3 and "exists already" in err
    assert (report_dir / "index.md").read_text() == before


def test_report_bad_log_leaves_nothing(tmp_path):
    out = tmp_path / "rep"
    code, _, err = run("report", tmp_path / "missing.mcap", "--out", out, "--plan-seeds", "0")
    assert code == 3 and "no such file" in err and err.count("\n") == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []
