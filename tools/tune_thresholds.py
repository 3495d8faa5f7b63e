"""Tune the detection thresholds' constants on training logs (issue 5, item 5).

For each threshold (`fixed`, `falanga`, `adaptive`; SPEC §5.3) it runs the real pipeline (the runs of
`tools/compare_detection.py`, the same code as `evproc detect`) over a grid of that threshold's
constants on the given `ball` and `static` training logs and picks, by one rule for all three:

- feasible: on every static log the rate of false detections is at most `--max-false-per-s`
  (0.5/s, the issue's `static` target) with `--confidence` (95 %): the one-sided Poisson upper
  bound on the rate, from the log's count of false detections and its duration, is within it. A
  10 s log passes with at most 1 false detection (bound 0.47/s; 2 give 0.63/s). Until the sixth
  session of 2026-12-22 the rule took the count's point estimate (3 in 10 s passed), and the
  default chosen so missed the target on 4 of the 5 evaluation seeds 101–105: a 10 s log's count
  is a noisy measure of the rate (README, `static`);
- among those, the most detections matched to the ball over the ball logs (object level, every
  window; the rate of the recall within 12 m moves with it, in steps too small to rank on);
- ties: fewer false detections per second on the ball logs, then on the static logs, then the
  grid's later entry (for `fixed` and `falanga` the higher threshold; for `adaptive` the higher
  `tau_min`, then `bias`, then `k_sigma`, the grid's order).

Grids (the constants not listed keep their defaults):
- fixed: `fixed_b` 0.06–0.30 in steps of 0.02;
- falanga: their released (a, b) = (0.5 s/rad, 0.2) scaled by 0.1–1.0 in steps of 0.1 (their ratio
  a/b kept; the released b is for unsmoothed ρ);
- adaptive: `k_sigma` 0.5–2.5 in steps of 0.5 × `bias` {0, 0.05, 0.1} × `tau_min` 0.08–0.14 in steps
  of 0.02 (`k_omega_s_rad`, `k_v_s_m`, `tau_max` as the paper's form has them: not tuned).

Never give it evaluation logs (the README's comparison is on seeds 100–105: it warns for a
seed ≥ 100 in a log's name). Writes a markdown report
(every grid point's figures and the choice) to `--out` and prints the chosen constants as
`--set` arguments. Usage, on seed 0 (`evproc simulate --scenario ball --seed 0 --out
datasets/ball_s0.mcap`, the same for static):

    .venv/bin/python tools/tune_thresholds.py --ball datasets/ball_s0.mcap \
        --static datasets/static_s0.mcap --jobs 2 --out tools/tune_thresholds.md
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from compare_detection import check_report_path, resolve_config, run_one, seed_of, write_report  # noqa: E402

Point = tuple[tuple[str, float], ...]
"""One grid point: ((dotted key suffix under detection.threshold, value), ...)."""


def _steps(lo: float, hi: float, step: float) -> list[float]:
    n = int(round((hi - lo) / step))
    return [round(lo + i * step, 6) for i in range(n + 1)]


def grids() -> dict[str, list[Point]]:
    """The grid of each threshold, lowest threshold first (module doc)."""
    fixed = [(("fixed_b", b),) for b in _steps(0.06, 0.30, 0.02)]
    falanga = [(("falanga_a", round(0.5 * s, 6)), ("falanga_b", round(0.2 * s, 6))) for s in _steps(0.1, 1.0, 0.1)]
    adaptive = [(("k_sigma", k), ("bias", b), ("tau_min", t))
                for t in _steps(0.08, 0.14, 0.02) for b in (0.0, 0.05, 0.1) for k in _steps(0.5, 2.5, 0.5)]
    return {"fixed": fixed, "falanga": falanga, "adaptive": adaptive}


def figures_of(ball: Sequence[Mapping[str, Any]], static: Sequence[Mapping[str, Any]],
               confidence: float = 0.95) -> dict[str, float]:
    """One grid point's figures from its runs (`compare_detection.run_one`'s answers):
    `ball_matched` (sum over the ball logs), `ball_false_per_s` (mean over them),
    `static_false_per_s` (the largest over the static logs) and `static_false_bound_per_s` (the
    largest over them of `poisson_upper_rate` at `confidence`, from each log's false detections,
    detections − matched, and the duration of its scored windows, `scored_s`, the one
    `false_per_s` divides by). ValueError naming the log when a run has no false detection rate
    (a log without ground truth)."""
    for r in [*ball, *static]:
        if r["object"].get("false_per_s") is None:
            raise ValueError(f"{r['log']}: no false detection rate (a log without ground truth labels?)")
    bounds = [poisson_upper_rate(int(r["object"]["detections"]) - int(r["object"]["matched"]),
                                 float(r["scored_s"]), confidence) for r in static]
    return {"ball_matched": float(sum(r["object"].get("matched", 0) for r in ball)),
            "ball_false_per_s": sum(r["object"]["false_per_s"] for r in ball) / len(ball),
            "static_false_per_s": max(r["object"]["false_per_s"] for r in static),
            "static_false_bound_per_s": max(bounds)}


def poisson_upper_rate(count: int, duration_s: float, confidence: float) -> float:
    """One-sided upper confidence bound (per second) on a Poisson rate from `count` events in
    `duration_s`: the rate λ at which P(K ≤ count) = 1 − confidence (the exact, Clopper–Pearson
    style bound; 0 events in 10 s at 95 %: 0.300/s). Bisection on the Poisson CDF, in log space."""
    if count < 0 or not duration_s > 0 or not 0.0 < confidence < 1.0:
        raise ValueError(f"poisson_upper_rate: count {count}, duration {duration_s} s, confidence {confidence}")

    log_alpha = math.log1p(-confidence)

    def log_cdf(mu: float) -> float:  # log P(K ≤ count; mu), summed in log space (no underflow)
        terms = [i * math.log(mu) - mu - math.lgamma(i + 1.0) for i in range(count + 1)] if mu > 0 else [0.0]
        top = max(terms)
        return top + math.log(math.fsum(math.exp(x - top) for x in terms))

    lo, hi = 0.0, count + 1.0
    while log_cdf(hi) > log_alpha:  # widen until the bound is inside
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        if log_cdf(mid) > log_alpha:
            lo = mid
        else:
            hi = mid
    return hi / duration_s


def choose(points: Sequence[Point], figures: Mapping[Point, Mapping[str, float]], max_false_per_s: float) -> Point | None:
    """The rule of the module doc. `figures[p]`: `figures_of`'s; feasible where
    `static_false_bound_per_s` ≤ `max_false_per_s`. None when no point is feasible (a NaN bound
    is not feasible; a NaN ball false rate ranks last). Ties go to the later point in `points`."""
    best: Point | None = None
    best_key: tuple[float, float, float, int] | None = None
    for i, p in enumerate(points):
        f = figures[p]
        if not f["static_false_bound_per_s"] <= max_false_per_s:
            continue
        ball_fps = f["ball_false_per_s"]
        key = (f["ball_matched"], -ball_fps if ball_fps == ball_fps else -math.inf, -f["static_false_per_s"], i)
        if best_key is None or key > best_key:
            best, best_key = p, key
    return best


def _sets(threshold: str, p: Point) -> list[str]:
    return [f"detection.threshold.method={threshold}"] + [f"detection.threshold.{k}={v:g}" for k, v in p]


def _label(p: Point) -> str:
    return ", ".join(f"{k} = {v:g}" for k, v in p)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ball", type=Path, action="append", required=True, help="A ball training log (repeatable).")
    ap.add_argument("--static", type=Path, action="append", required=True,
                    help="A static training log (repeatable).")
    ap.add_argument("--method", default="nonlinear", help="Compensation method (default nonlinear).")
    ap.add_argument("--thresholds", default="fixed,falanga,adaptive")
    ap.add_argument("--max-false-per-s", type=float, default=0.5)
    ap.add_argument("--confidence", type=float, default=0.95,
                    help="Confidence of the static logs' false-rate bound (default 0.95).")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="Markdown report (default: stdout only).")
    a = ap.parse_args(argv)
    if not 0.0 < a.confidence < 1.0:
        ap.error(f"--confidence must lie in (0, 1), got {a.confidence:g}")
    for log in [*a.ball, *a.static]:
        if not log.is_file():
            ap.error(f"{log}: no such file")
        seed = seed_of(log.name)
        if seed is not None and seed >= 100:
            print(f"warning: {log} looks like an evaluation log (seed {seed})", file=sys.stderr)
    all_grids = grids()
    thresholds = [t for t in a.thresholds.split(",") if t]
    if not thresholds:
        ap.error("--thresholds: none given")
    for t in thresholds:
        if t not in all_grids:
            ap.error(f"unknown threshold {t} (choose from {', '.join(all_grids)})")
    resolve_config(_sets(thresholds[0], all_grids[thresholds[0]][0]))  # fail early on a bad key
    check_report_path(a.out, [*a.ball, *a.static])
    jobs = [(str(log), a.method, t, _sets(t, p), t, p, kind)
            for t in thresholds for p in all_grids[t]
            for kind, logs in (("ball", a.ball), ("static", a.static)) for log in logs]
    t0 = time.perf_counter()
    runs = [j[:4] for j in jobs]
    if a.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(a.jobs) as pool:
            results = pool.map(run_one, runs, chunksize=1)
    else:
        results = [run_one(r) for r in runs]
    per: dict[tuple[str, Point], dict[str, list[dict[str, Any]]]] = {}
    for j, r in zip(jobs, results):
        per.setdefault((j[4], j[5]), {"ball": [], "static": []})[j[6]].append(r)

    lines = ["# Detection thresholds: tuning on training logs\n",
             f"Command: `.venv/bin/python tools/tune_thresholds.py {' '.join(sys.argv[1:] if argv is None else argv)}`\n",
             (f"Compensation `{a.method}`. Rule (tools/tune_thresholds.py): at most {a.max_false_per_s:g} false "
              f"detections/s on every static log with {a.confidence:.0%} confidence (the one-sided Poisson upper "
              "bound from the log's count and duration), then the most detections matched to the ball, then fewer false "
              "detections/s on ball, then on static, then the later grid entry (higher τ_min, bias, k_σ). Ball logs: "
              f"{', '.join(p.name for p in a.ball)}; static logs: {', '.join(p.name for p in a.static)}.\n")]
    chosen: dict[str, Point | None] = {}
    for t in thresholds:
        figures: dict[Point, dict[str, float]] = {}
        table = [f"| constants | ball matched | ball R (≤12 m) | ball false/s | static false/s | "
                 f"static bound ({a.confidence:.0%}) |",
                 "|---|---:|---:|---:|---:|---:|"]
        for p in all_grids[t]:
            runs_p = per[(t, p)]
            ball, static = runs_p["ball"], runs_p["static"]
            try:
                f = figures_of(ball, static, a.confidence)
            except ValueError as exc:
                raise SystemExit(f"tune_thresholds: {exc}") from None
            figures[p] = f
            recall = [r["near"].get("recall") for r in ball]
            rtxt = " / ".join("–" if v is None else f"{v:.2f}" for v in recall)
            table.append(f"| {_label(p)} | {f['ball_matched']:.0f} | {rtxt} | {f['ball_false_per_s']:.2f} | "
                         f"{f['static_false_per_s']:.2f} | {f['static_false_bound_per_s']:.2f} |")
        chosen[t] = choose(all_grids[t], figures, a.max_false_per_s)
        pick = "none feasible" if chosen[t] is None else _label(chosen[t])
        lines += [f"## {t}\n", f"Chosen: **{pick}**\n", "\n".join(table) + "\n"]
    defaults = resolve_config([]).detection.threshold
    lines.append("## Chosen against the defaults (evproc/config.py)\n")
    for t in thresholds:
        p = chosen[t]
        if p is None:
            lines.append(f"- {t}: none feasible")
            continue
        now = ", ".join(f"{k} = {getattr(defaults, k):g}" for k, _ in p)
        same = all(abs(getattr(defaults, k) - v) < 1e-9 for k, v in p)
        lines.append(f"- {t}: {_label(p)} ({'the default' if same else 'default: ' + now})")
    text = "\n".join(lines) + "\n"
    print(text)
    for t in thresholds:
        if chosen[t] is not None:
            print(" ".join(f"--set {s}" for s in _sets(t, chosen[t])[1:]), file=sys.stderr)
    print(f"({len(jobs)} runs in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if a.out is not None:
        write_report(a.out, text)


if __name__ == "__main__":
    main()
