"""tools/tune_thresholds.py: the grids, the selection rule, and one real run on a synthetic log."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"


@pytest.fixture(scope="module")
def tune():
    sys.path.insert(0, str(TOOLS))
    try:
        spec = importlib.util.spec_from_file_location("tune_thresholds", TOOLS / "tune_thresholds.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.path.remove(str(TOOLS))


def test_grids(tune):
    g = tune.grids()
    assert [p[0][1] for p in g["fixed"]] == pytest.approx([0.06 + 0.02 * i for i in range(13)])
    # falanga: the released (0.5, 0.2) scaled, ratio a/b = 2.5 kept, the released pair last
    assert len(g["falanga"]) == 10
    assert all(dict(p)["falanga_a"] / dict(p)["falanga_b"] == pytest.approx(2.5) for p in g["falanga"])
    assert dict(g["falanga"][-1]) == {"falanga_a": 0.5, "falanga_b": 0.2}
    assert dict(g["falanga"][3]) == pytest.approx({"falanga_a": 0.2, "falanga_b": 0.08})
    assert len(g["adaptive"]) == 5 * 3 * 4 and len(set(g["adaptive"])) == 60
    from evproc.config import ThresholdConfig

    d = ThresholdConfig()  # the defaults are grid points
    assert {"k_sigma": d.k_sigma, "bias": d.bias, "tau_min": d.tau_min} in [dict(p) for p in g["adaptive"]]
    assert (("fixed_b", d.fixed_b),) in g["fixed"]
    assert (("falanga_a", d.falanga_a), ("falanga_b", d.falanga_b)) in g["falanga"]


def test_choose_rule(tune):
    pts = [(("b", float(i)),) for i in range(6)]
    fig = {
        pts[0]: {"ball_matched": 50, "ball_false_per_s": 0.0, "static_false_per_s": 0.9},  # infeasible
        pts[1]: {"ball_matched": 30, "ball_false_per_s": 0.4, "static_false_per_s": 0.5},  # 0.5 is allowed
        pts[2]: {"ball_matched": 30, "ball_false_per_s": 0.2, "static_false_per_s": 0.5},  # fewer false on ball
        pts[3]: {"ball_matched": 30, "ball_false_per_s": 0.2, "static_false_per_s": 0.1},  # fewer on static
        pts[4]: {"ball_matched": 30, "ball_false_per_s": 0.2, "static_false_per_s": 0.1},  # a tie: the later
        pts[5]: {"ball_matched": 10, "ball_false_per_s": 0.0, "static_false_per_s": 0.0},
    }
    assert tune.choose(pts, fig, 0.5) == pts[4]
    assert tune.choose(pts, fig, 1.0) == pts[0]
    assert tune.choose(pts[:3], fig, 0.5) == pts[2]
    assert tune.choose(pts[:1], fig, 0.5) is None
    nan = {"ball_matched": 99, "ball_false_per_s": 0.0, "static_false_per_s": float("nan")}
    assert tune.choose([pts[5], pts[0]], {pts[5]: fig[pts[5]], pts[0]: nan}, 0.5) == pts[5]  # NaN: not feasible


def test_choose_ranks_ball_false_detections_before_static_ones(tune):
    a, b = (("b", 0.0),), (("b", 1.0),)
    fig = {a: {"ball_matched": 5, "ball_false_per_s": 0.1, "static_false_per_s": 0.4},
           b: {"ball_matched": 5, "ball_false_per_s": 0.2, "static_false_per_s": 0.0}}
    assert tune.choose([a, b], fig, 0.5) == a and tune.choose([b, a], fig, 0.5) == a
    nan = {a: {**fig[a], "ball_false_per_s": float("nan")}, b: fig[b]}
    assert tune.choose([a, b], nan, 0.5) == b and tune.choose([b, a], nan, 0.5) == b  # NaN ranks last


def test_figures_of(tune):
    def run(log, matched, fps):
        return {"log": log, "object": {"matched": matched, "false_per_s": fps}}

    f = tune.figures_of([run("b1", 10, 0.2), run("b2", 4, 0.6)], [run("s1", 0, 0.3), run("s2", 0, 0.7)])
    assert f == pytest.approx({"ball_matched": 14, "ball_false_per_s": 0.4, "static_false_per_s": 0.7})
    with pytest.raises(ValueError, match="s3: no false detection rate"):
        tune.figures_of([run("b1", 1, 0.0)], [{"log": "s3", "object": {}}])


def test_run_on_a_synthetic_log(tune, tmp_path, capsys):
    """The whole tool, `fixed` only, the ball log as both training logs: the report's choice is
    the feasible row with the most matched detections (ties: the higher b)."""
    from tests.test_detect_pipeline import write_ball_log

    log = write_ball_log(tmp_path / "ball.mcap")
    out = tmp_path / "tune.md"
    tune.main(["--ball", str(log), "--static", str(log), "--thresholds", "fixed", "--max-false-per-s", "100",
               "--out", str(out)])
    text = out.read_text()
    rows = re.findall(r"^\| fixed_b = ([0-9.]+) \| (\d+) \| [^|]+ \| ([0-9.]+) \| ([0-9.]+) \|$", text, re.M)
    assert len(rows) == 13
    matched = [int(r[1]) for r in rows]
    assert max(matched) > 0  # the ball is found at some b
    assert matched[-1] < max(matched)  # and lost at the highest (b = 0.30 is above the ball's ρ)
    best = max(range(13), key=lambda i: (matched[i], -float(rows[i][2]), -float(rows[i][3]), i))
    chosen = re.search(r"Chosen: \*\*fixed_b = ([0-9.]+)\*\*", text).group(1)
    assert float(chosen) == pytest.approx(float(rows[best][0]))
    assert "--set detection.threshold.fixed_b=" + chosen in capsys.readouterr().err
