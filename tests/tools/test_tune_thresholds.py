"""tools/tune_thresholds.py: the grids, the selection rule, and one real run on a synthetic log."""

from __future__ import annotations

import importlib.util
import math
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
        pts[0]: {"ball_matched": 50, "ball_false_per_s": 0.0, "static_false_per_s": 0.9, "static_false_bound_per_s": 0.9},  # infeasible
        pts[1]: {"ball_matched": 30, "ball_false_per_s": 0.4, "static_false_per_s": 0.5, "static_false_bound_per_s": 0.5},  # 0.5 is allowed
        pts[2]: {"ball_matched": 30, "ball_false_per_s": 0.2, "static_false_per_s": 0.5, "static_false_bound_per_s": 0.5},  # fewer false on ball
        pts[3]: {"ball_matched": 30, "ball_false_per_s": 0.2, "static_false_per_s": 0.1, "static_false_bound_per_s": 0.1},  # fewer on static
        pts[4]: {"ball_matched": 30, "ball_false_per_s": 0.2, "static_false_per_s": 0.1, "static_false_bound_per_s": 0.1},  # a tie: the later
        pts[5]: {"ball_matched": 10, "ball_false_per_s": 0.0, "static_false_per_s": 0.0, "static_false_bound_per_s": 0.0},
    }
    assert tune.choose(pts, fig, 0.5) == pts[4]
    assert tune.choose(pts, fig, 1.0) == pts[0]
    assert tune.choose(pts[:3], fig, 0.5) == pts[2]
    assert tune.choose(pts[:1], fig, 0.5) is None
    nan = {"ball_matched": 99, "ball_false_per_s": 0.0, "static_false_per_s": float("nan"), "static_false_bound_per_s": float("nan")}
    assert tune.choose([pts[5], pts[0]], {pts[5]: fig[pts[5]], pts[0]: nan}, 0.5) == pts[5]  # NaN: not feasible


def test_choose_ranks_ball_false_detections_before_static_ones(tune):
    a, b = (("b", 0.0),), (("b", 1.0),)
    fig = {a: {"ball_matched": 5, "ball_false_per_s": 0.1, "static_false_per_s": 0.4, "static_false_bound_per_s": 0.4},
           b: {"ball_matched": 5, "ball_false_per_s": 0.2, "static_false_per_s": 0.0, "static_false_bound_per_s": 0.0}}
    assert tune.choose([a, b], fig, 0.5) == a and tune.choose([b, a], fig, 0.5) == a
    nan = {a: {**fig[a], "ball_false_per_s": float("nan")}, b: fig[b]}
    assert tune.choose([a, b], nan, 0.5) == b and tune.choose([b, a], nan, 0.5) == b  # NaN ranks last


def test_poisson_upper_rate(tune):
    # the exact one-sided 95 % bounds (chi-square quantiles / 2: 2.996, 4.744, 6.296, 7.754 events)
    got = [tune.poisson_upper_rate(k, 10.0, 0.95) for k in range(4)]
    assert got == pytest.approx([0.29957, 0.47439, 0.62958, 0.77537], abs=2e-5)
    assert tune.poisson_upper_rate(1, 20.0, 0.95) == pytest.approx(0.47439 / 2, abs=1e-5)  # per second
    assert tune.poisson_upper_rate(0, 10.0, 0.5) == pytest.approx(math.log(2) / 10)
    # large counts and confidences near 1 (exp(-mu) underflowed past mu ≈ 745; the bracket was too small)
    assert tune.poisson_upper_rate(1000, 1.0, 0.95) == pytest.approx(1053.60, abs=0.05)
    assert tune.poisson_upper_rate(5000, 1.0, 0.95) == pytest.approx(5117.89, abs=0.05)
    assert tune.poisson_upper_rate(0, 1.0, 1 - 1e-10) == pytest.approx(math.log(1e10), rel=1e-6)
    for bad in ((-1, 10.0, 0.95), (0, 0.0, 0.95), (0, 10.0, 1.0)):
        with pytest.raises(ValueError):
            tune.poisson_upper_rate(*bad)


def test_the_static_bound_decides_feasibility(tune):
    """A 10 s static log with 1 false detection passes at 0.5/s (bound 0.47), with 2 not (0.63),
    though 0.2/s is under 0.5: the count of one short log is a noisy measure of the rate."""
    def run(log, detections, matched, duration_s=10.0):
        return {"log": log, "duration_s": duration_s, "scored_s": duration_s,
                "object": {"detections": detections, "matched": matched, "false_per_s": (detections - matched) / duration_s}}

    one, two = (("b", 0.0),), (("b", 1.0),)
    fig = {one: tune.figures_of([run("ball", 20, 10)], [run("static", 1, 0)]),
           two: tune.figures_of([run("ball", 30, 20)], [run("static", 2, 0)])}
    assert fig[two]["static_false_per_s"] == pytest.approx(0.2)
    assert fig[two]["static_false_bound_per_s"] == pytest.approx(0.62958, abs=1e-4)
    assert tune.choose([one, two], fig, 0.5) == one  # the more matched point is not feasible
    assert tune.choose([one, two], fig, 0.7) == two


def test_figures_of(tune):
    def run(log, matched, fps, detections=None):
        return {"log": log, "duration_s": 10.0, "scored_s": 10.0,
                "object": {"matched": matched, "false_per_s": fps,
                           "detections": matched + round(fps * 10) if detections is None else detections}}

    f = tune.figures_of([run("b1", 10, 0.2), run("b2", 4, 0.6)], [run("s1", 0, 0.3), run("s2", 0, 0.7)])
    assert f == pytest.approx({"ball_matched": 14, "ball_false_per_s": 0.4, "static_false_per_s": 0.7,
                               "static_false_bound_per_s": tune.poisson_upper_rate(7, 10.0, 0.95)})
    # the bound divides by the scored windows' duration, as `false_per_s` does, not by the log's span
    s = {"log": "s4", "duration_s": 12.0, "scored_s": 8.0, "object": {"matched": 0, "detections": 4,
                                                                       "false_per_s": 0.5}}
    assert tune.figures_of([run("b1", 1, 0.0)], [s])["static_false_bound_per_s"] == pytest.approx(
        tune.poisson_upper_rate(4, 8.0, 0.95))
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
    rows = re.findall(r"^\| fixed_b = ([0-9.]+) \| (\d+) \| [^|]+ \| ([0-9.]+) \| ([0-9.]+) \| [0-9.]+ \|$", text, re.M)
    assert len(rows) == 13
    matched = [int(r[1]) for r in rows]
    assert max(matched) > 0  # the ball is found at some b
    assert matched[-1] < max(matched)  # and lost at the highest (b = 0.30 is above the ball's ρ)
    best = max(range(13), key=lambda i: (matched[i], -float(rows[i][2]), -float(rows[i][3]), i))
    chosen = re.search(r"Chosen: \*\*fixed_b = ([0-9.]+)\*\*", text).group(1)
    assert float(chosen) == pytest.approx(float(rows[best][0]))
    assert "--set detection.threshold.fixed_b=" + chosen in capsys.readouterr().err
