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


def test_report_compares_the_paper_s_detection_with_the_depth_cue(tmp_path):
    """On a log with a ball coming closer, depth and odometry: a second detection run with the
    depth-motion cue (its detections from depth counted in the text), and a table of both runs'
    headline metrics, cell for cell those of their metrics.json."""
    import csv
    import json

    from evproc.report.document import _cell
    from tests.test_detect_pipeline import write_ball_log

    report_dir = tmp_path / "rep"
    code, _, err = run("report", write_ball_log(tmp_path / "ball.mcap"), "--out", report_dir, "--plan-seeds", "0")
    assert code == 0, err
    for name in ("detect/metrics.json", "detect_depth_cue/metrics.json", "detect_depth_cue/detections.csv",
                 "detect_depth_cue/config.yaml", "fig_detections_depth_cue.png"):
        assert (report_dir / name).exists(), name
    assert "enabled: true" in (report_dir / "detect_depth_cue" / "config.yaml").read_text()
    md = (report_dir / "index.md").read_text()
    assert "## Detection with the depth-motion cue" in md
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in md.splitlines() if line.startswith(("| the paper's", "| with the depth-motion cue"))}
    assert set(rows) == {"the paper's", "with the depth-motion cue"}
    for label, folder in (("the paper's", "detect"), ("with the depth-motion cue", "detect_depth_cue")):
        m = json.loads((report_dir / folder / "metrics.json").read_text())
        near = m["object_within_range"]
        warn = [v.get("collision_warning_time_before_closest_approach_s") for v in m.get("per_obstacle", {}).values()]
        assert rows[label] == [*(_cell(v) for v in (near["precision"], near["recall"], m["object"]["false_per_s"],
                                                    m["position_error_m"]["median"], m["first_detection_range_m"])),
                               " / ".join("–" if w is None else f"{w:.2f}" for w in warn) or "–"]
    assert "detect (depth cue)" in md  # its time in the runtime table
    sources = {}
    for folder in ("detect", "detect_depth_cue"):
        with (report_dir / folder / "detections.csv").open() as fh:
            sources[folder] = [r["source"] for r in csv.DictReader(fh)]
    assert "depth" not in sources["detect"] and sources["detect_depth_cue"].count("depth") >= 1
    assert f"{len(sources['detect_depth_cue'])} detections ({sources['detect_depth_cue'].count('depth')} from depth)" in md


def test_depth_cue_run_only_on_logs_with_its_streams(tmp_path):
    """No second run without odometry (every stream kind is a key of `Log.streams`, a missing one
    None) or with the cue configured already."""
    import dataclasses

    from evproc.config import Config
    from evproc.report.build import _depth_cue_config
    from tests.test_detect_pipeline import write_ball_log

    cfg = Config()
    full = _depth_cue_config(write_ball_log(tmp_path / "ball.mcap"), cfg)
    assert full is not None and full.detection.depth_cue.enabled
    assert _depth_cue_config(write_ball_log(tmp_path / "no_odom.mcap", odometry=False), cfg) is None
    assert _depth_cue_config(write_ball_log(tmp_path / "no_depth.mcap", depth=False), cfg) is None
    on = dataclasses.replace(cfg, detection=full.detection)
    assert _depth_cue_config(tmp_path / "ball.mcap", on) is None


def test_report_says_when_the_depth_cue_could_not_run(tmp_path):
    """Depth, its calibration and odometry but no depth transform: the cue's run says it could not
    run, with no table or figure of its own."""
    from tests.test_detect_pipeline import write_ball_log

    report_dir = tmp_path / "rep"
    log = write_ball_log(tmp_path / "ball.mcap", depth_transform=False)
    code, _, err = run("report", log, "--out", report_dir, "--plan-seeds", "0")
    assert code == 0, err
    md = (report_dir / "index.md").read_text()
    assert "## Detection with the depth-motion cue" in md
    assert "The depth-motion cue could not run on this log (depth cue: needs a usable depth stream" in md
    assert "| with the depth-motion cue" not in md and not (report_dir / "fig_detections_depth_cue.png").exists()


def test_all_logs_table_goes_log_by_log_and_names_the_configured_cue():
    """The all-logs detection table: each log's runs together, in the logs' order; the first run
    is called the paper's only when the configuration leaves the cue off."""
    from evproc.report.build import LogSection, _combined
    from evproc.report.document import Document

    def metrics(p: float) -> dict:
        return {"object": {"precision": p, "recall": 0.5, "false_per_s": 0.1}, "position_error_m": {"median": 0.2}}

    sections = [LogSection("a", "a", metrics=metrics(0.1), metrics_depth_cue=metrics(0.2)),
                LogSection("b", "b", metrics=metrics(0.3), metrics_depth_cue=metrics(0.4)),
                LogSection("c", "c", metrics=metrics(0.5))]
    for configured, first in ((False, "the paper's"), (True, "with the depth-motion cue (configured)")):
        doc = Document("t")
        _combined(doc, sections, ["none"], configured)
        table = [b for b in doc.blocks if b[0] == "table" and "detection" in b[1]][0]
        assert [(r[0], r[1], r[2]) for r in table[2]] == [
            ("a", first, 0.1), ("a", "with the depth-motion cue", 0.2), ("b", first, 0.3),
            ("b", "with the depth-motion cue", 0.4), ("c", first, 0.5)]
    sections[2].cue_unused = True  # configured, but the log lacks what the cue needs
    doc = Document("t")
    _combined(doc, sections, ["none"], True)
    table = [b for b in doc.blocks if b[0] == "table" and "detection" in b[1]][0]
    assert table[2][-1][1] == "with the depth-motion cue (configured; it could not run on this log)"


def test_report_with_the_cue_configured_says_where_it_could_not_run(tmp_path):
    """`--config` turning the cue on, a log without the depth transform: the all-logs table says
    the configured cue could not run there."""
    from tests.test_detect_pipeline import write_ball_log

    cfg = tmp_path / "cue.yaml"
    cfg.write_text("detection:\n  depth_cue:\n    enabled: true\n")
    logs = [write_ball_log(tmp_path / "a.mcap"), write_ball_log(tmp_path / "b.mcap", depth_transform=False)]
    report_dir = tmp_path / "rep"
    code, _, err = run("report", *logs, "--out", report_dir, "--plan-seeds", "0", "--config", cfg)
    assert code == 0, err
    rows = [ln for ln in (report_dir / "index.md").read_text().splitlines() if ln.startswith(("| a ", "| b "))]
    labels = [ln.split("|")[2].strip() for ln in rows if "depth-motion cue" in ln]
    assert labels == ["with the depth-motion cue (configured)",
                      "with the depth-motion cue (configured; it could not run on this log)"]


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
