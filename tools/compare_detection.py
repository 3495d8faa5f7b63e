"""Detection comparison: compensation methods × thresholds on simulator logs (issue 5, item 5).

Runs the real pipeline (`evproc.pipeline.DetectionPipeline`, the same code as `evproc detect`) for
every (log, method, threshold) and writes a markdown table per log with the ground-truth metrics:
object precision/recall within `scoring.range_m` (12 m) and overall, false detections per second,
median 3D position and speed error of the tracks, first-detection range, collision warning time
before the closest approach, and the CPU time per run.

    .venv/bin/python tools/compare_detection.py datasets/ball_s101.mcap \
        datasets/aggressive-ball_s101.mcap datasets/static_s101.mcap --jobs 2 \
        --out tools/compare_detection.md

`--set detection.threshold.fixed_b=0.1` (repeatable) overrides a configuration value (dotted path,
YAML value); `--thresholds fixed --methods nonlinear` restrict the grid (used to tune baselines on
training logs only).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing
import re
import sys
import time
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evproc.config import Config, from_dict, to_dict

METHODS = ("none", "linear", "nonlinear", "rigid")
THRESHOLDS = ("fixed", "falanga", "adaptive")


def resolve_config(sets: list[str]) -> Config:
    """Default `Config` with `path.to.key=value` overrides (value parsed as YAML)."""
    data = to_dict(Config())
    for item in sets:
        key, _, value = item.partition("=")
        node = data
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node[p]
        if leaf not in node:
            raise SystemExit(f"--set: unknown key {key!r}")
        node[leaf] = yaml.safe_load(value)
    return from_dict(Config, data)


def write_report(path: Path, text: str) -> None:
    """`text` into `path` atomically (a report of an earlier run is replaced, never half-written);
    SystemExit with one line where it cannot be written."""
    from evproc.errors import EvprocError
    from evproc.io.atomic import atomic_output

    try:
        with atomic_output(path, overwrite=True) as tmp:
            tmp.write_text(text)
    except EvprocError as exc:
        raise SystemExit(f"{Path(sys.argv[0]).name}: {exc}") from None


def check_report_path(path: Path | None, logs: list[Path]) -> None:
    """Fail at once (one line) where `--out` could not be written or is one of `logs`, before the
    runs."""
    from evproc.errors import EvprocError
    from evproc.io.atomic import check_writable

    if path is not None:
        try:
            check_writable(path, overwrite=True, inputs=logs)
        except EvprocError as exc:
            raise SystemExit(f"{Path(sys.argv[0]).name}: {exc}") from None


def run_one(args: tuple[str, str, str, list[str]]) -> dict[str, Any]:
    """One pipeline run → the table's figures (and the full metrics)."""
    from evproc.io.reader import open_log
    from evproc.pipeline import DetectionPipeline

    log_path, method, threshold, sets = args
    cfg = resolve_config(sets)
    det = dataclasses.replace(cfg.detection,
                              threshold=dataclasses.replace(cfg.detection.threshold, method=threshold))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    with open_log(log_path, cfg.io) as L:
        pipe = DetectionPipeline(L, cfg.compensation, det, method)
        for _ in pipe:
            pass
        duration_s = (L.end_ns - L.start_ns) * 1e-9
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    m = pipe.metrics() or {}
    warn = [v.get("collision_warning_time_before_closest_approach_s")
            for v in m.get("per_obstacle", {}).values()]
    warn = [w for w in warn if w is not None]
    return {
        "log": log_path, "method": pipe.method, "threshold": threshold,
        "near": m.get("object_within_range", {}), "object": m.get("object", {}),
        "event": m.get("event", {}),
        "pos_err": m.get("position_error_m", {}).get("median"),
        "speed_err": m.get("speed_error_m_s", {}).get("median"),
        "first_range": m.get("first_detection_range_m"),
        "warning_s": max(warn) if warn else None,
        "tracks": pipe.stats.tracks_born, "cpu_s": cpu, "wall_s": wall, "duration_s": duration_s,
        "scored_s": m.get("duration_s"),
    }


RANGE_BINS_M = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 16.0, 25.0)
MOTION_BINS_PX = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 1e9)
"""Image motion of the obstacle's centre per window (px, undistorted): its projection at this
window's end against the previous window's."""


def range_analysis(log_path: str, method: str, sets: list[str]) -> str:
    """Per range bin of the obstacle (camera–centre distance at the window end): windows, events
    on the obstacle, the smoothed ρ on its pixels (mean, max) against the background's 99th
    percentile, the threshold τ, and the share of windows where it was detected. A second table:
    the same share per bin of the obstacle's image motion per window (within `scoring.range_m`,
    windows where it is present), the quantity the mean-timestamp image responds to."""
    import numpy as np

    from evproc.detection import pixel_index
    from evproc.io.reader import open_log
    from evproc.pipeline import DetectionPipeline
    from evproc.types import LABEL_STATIC

    cfg = resolve_config(sets)
    acc: dict[int, list[list[float]]] = {}
    motion: dict[int, list[float]] = {}
    last_px: dict[int, tuple[int, np.ndarray]] = {}
    with open_log(log_path, cfg.io) as L:
        pipe = DetectionPipeline(L, cfg.compensation, cfg.detection, method)
        for r in pipe:
            w = r.compensation.window
            if r.perception is None or w.labels is None or w.obstacles is None or r.p_world_cam is None:
                continue
            for ob in w.obstacles.obstacles:
                rng_m = float(np.linalg.norm(np.asarray(ob.centre_world_m) - r.p_world_cam))
                b = int(np.searchsorted(RANGE_BINS_M, rng_m, side="right")) - 1
                res = r.perception.result
                idx, inside = pixel_index(r.x, r.y, pipe.width, pipe.height)
                on = inside & (w.labels == ob.id)
                bg = inside & (w.labels == LABEL_STATIC)
                rho = res.rho.ravel()
                ball_px = np.unique(idx[on])
                bg_px = np.setdiff1d(np.unique(idx[bg]), ball_px)
                detected = r.score is not None and ob.id in r.score.matches
                odo = w.odometry
                if odo is not None:
                    R_wc = odo.R_world_body @ pipe.R_body_cam
                    p_c = R_wc.T @ (np.asarray(ob.centre_world_m) - r.p_world_cam)
                    if p_c[2] > 0.1:
                        px = (pipe.K @ (p_c / p_c[2]))[:2]
                        prev = last_px.get(ob.id)
                        present = np.count_nonzero(on) >= cfg.detection.scoring.presence_min_events
                        if prev is not None and prev[0] == w.index - 1 and present and rng_m <= cfg.detection.scoring.range_m:
                            mb = int(np.searchsorted(MOTION_BINS_PX, float(np.linalg.norm(px - prev[1])), side="right")) - 1
                            motion.setdefault(mb, []).append(float(detected))
                        last_px[ob.id] = (w.index, px)
                row = [float(np.count_nonzero(on)),
                       float(rho[ball_px].mean()) if ball_px.size else math.nan,
                       float(rho[ball_px].max()) if ball_px.size else math.nan,
                       float(np.percentile(rho[bg_px], 99)) if bg_px.size else math.nan,
                       res.threshold, float(detected)]
                acc.setdefault(b, []).append(row)
    lines = [f"Range analysis, {Path(log_path).name}, {method}:\n",
             ("| range (m) | windows | events on obstacle (median) | ρ on obstacle, mean | ρ on obstacle, max "
              "| ρ background p99 | τ | detected |"), "|---|" + "---:|" * 7]
    for b in sorted(acc):
        if b < 0 or b >= len(RANGE_BINS_M) - 1:
            continue
        a = np.array(acc[b])
        lo, hi = RANGE_BINS_M[b], RANGE_BINS_M[b + 1]
        lines.append(f"| {lo:g}–{hi:g} | {len(a)} | {np.median(a[:, 0]):.0f} | {np.nanmedian(a[:, 1]):.3f} | "
                     f"{np.nanmedian(a[:, 2]):.3f} | {np.nanmedian(a[:, 3]):.3f} | {np.median(a[:, 4]):.3f} | "
                     f"{a[:, 5].mean():.2f} |")
    lines += ["", f"By image motion of the obstacle per window (within {cfg.detection.scoring.range_m:g} m, present):\n",
              "| motion (px per window) | windows | detected |", "|---|---:|---:|"]
    for b in sorted(motion):
        lo, hi = MOTION_BINS_PX[b], MOTION_BINS_PX[b + 1]
        label = f"≥ {lo:g}" if hi > 1e8 else f"{lo:g}–{hi:g}"
        lines.append(f"| {label} | {len(motion[b])} | {np.mean(motion[b]):.2f} |")
    return "\n".join(lines) + "\n"


def _f(v: Any, d: int = 2) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{d}f}"


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| method | threshold | P (≤12 m) | R (≤12 m) | P | R | false/s | event F1 | pos. err. (m) "
            "| speed err. (m/s) | first det. (m) | warning (s) | tracks | CPU (s) |")
    lines = [head, "|" + "|".join(["---"] * 2 + ["---:"] * 12) + "|"]
    for r in rows:
        n, o = r["near"], r["object"]
        lines.append("| " + " | ".join([
            r["method"], r["threshold"], _f(n.get("precision")), _f(n.get("recall")),
            _f(o.get("precision")), _f(o.get("recall")), _f(o.get("false_per_s")),
            _f(r["event"].get("f1")), _f(r["pos_err"]), _f(r["speed_err"]), _f(r["first_range"], 1),
            _f(r["warning_s"]), str(r["tracks"]), _f(r["cpu_s"], 1)]) + " |")
    return "\n".join(lines) + "\n"


_SCENARIO_SEED = re.compile(r"(.+)_s([0-9]+)")


def scenario_of(log_name: str) -> str:
    """`ball_s102.mcap` → `ball` (the stem before its `_s<seed>`; the stem when it has none)."""
    stem = Path(log_name).stem
    m = _SCENARIO_SEED.fullmatch(stem)
    return m.group(1) if m else stem


def seed_of(log_name: str) -> int | None:
    """`ball_s102.mcap` → 102 (the seed in `evproc simulate`'s default name); None without one."""
    m = _SCENARIO_SEED.fullmatch(Path(log_name).stem)
    return int(m.group(2)) if m else None


def _values(rows: list[dict[str, Any]], get: Any) -> list[float]:
    out = [get(r) for r in rows]
    return [float(v) for v in out if v is not None and math.isfinite(float(v))]


def across_logs(results: list[dict[str, Any]], max_false_per_s: float = 0.5) -> str:
    """One row per (scenario, method, threshold) over that scenario's logs, where it has several
    (seeds): mean and range of the precision and recall within range, mean and largest false/s and
    on how many logs it is at most `max_false_per_s`, the median of the logs' median position
    errors, the shortest warning and the median first-detection range; a cell over fewer logs than
    the row's (a log without a warning, say) says over how many ("[2 of 3]"). Logs are told apart
    by `r["log"]` (their path). "" with no such scenario."""
    by: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in results:
        by.setdefault((scenario_of(r["log"]), r["method"], r["threshold"]), []).append(r)
    keys = [k for k, rows in by.items() if len(rows) > 1]
    if not keys:
        return ""

    def mean_range(v: list[float]) -> str:
        return "–" if not v else f"{sum(v) / len(v):.2f} ({min(v):.2f}–{max(v):.2f})"

    def over(text: str, v: list[float], n: int) -> str:
        return text if not v or len(v) == n else f"{text} [{len(v)} of {n}]"

    def median(v: list[float]) -> float | None:
        if not v:
            return None
        v = sorted(v)
        return v[len(v) // 2] if len(v) % 2 else 0.5 * (v[len(v) // 2 - 1] + v[len(v) // 2])

    lines = ["## Across logs (mean (min–max) over each scenario's logs)\n",
             f"| scenario | method | threshold | logs | P (≤12 m) | R (≤12 m) | false/s | ≤ {max_false_per_s:g} false/s "
             "| pos. err. (m, median) | warning (s, min) | first det. (m, median) |",
             "|" + "|".join(["---"] * 3 + ["---:"] * 8) + "|"]
    for k in keys:
        rows, n = by[k], len(by[k])
        prec = _values(rows, lambda r: r["near"].get("precision"))
        rec = _values(rows, lambda r: r["near"].get("recall"))
        fps = _values(rows, lambda r: r["object"].get("false_per_s"))
        pos = _values(rows, lambda r: r["pos_err"])
        warn = _values(rows, lambda r: r["warning_s"])
        first = _values(rows, lambda r: r["first_range"])
        lines.append("| " + " | ".join([
            *k, str(n), over(mean_range(prec), prec, n), over(mean_range(rec), rec, n),
            over(mean_range(fps), fps, n), f"{sum(f <= max_false_per_s + 1e-9 for f in fps)} of {n}",
            over(_f(median(pos)), pos, n), over(_f(min(warn) if warn else None), warn, n),
            over(_f(median(first), 1), first, n)]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--thresholds", default=",".join(THRESHOLDS))
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="Markdown output (default: stdout only).")
    ap.add_argument("--range-analysis", action="store_true",
                    help="Also tabulate, per obstacle range bin, events and ρ on the obstacle vs the "
                         "background (first method of --methods, logs with obstacles).")
    a = ap.parse_args(argv)
    a.logs = list(dict.fromkeys(a.logs))  # a log given twice is run once
    for log in a.logs:
        if not log.exists():
            ap.error(f"{log}: no such file or folder")
    check_report_path(a.out, a.logs)
    methods = [m for m in a.methods.split(",") if m]
    thresholds = [t for t in a.thresholds.split(",") if t]
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m}")
    for t in thresholds:
        if t not in THRESHOLDS:
            ap.error(f"unknown threshold {t}")
    resolve_config(a.sets)  # fail early
    jobs = [(str(log), m, t, a.sets) for log in a.logs for m in methods for t in thresholds]
    t0 = time.perf_counter()
    if a.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(a.jobs) as pool:
            results = pool.map(run_one, jobs, chunksize=1)
    else:
        results = [run_one(j) for j in jobs]
    cfg = resolve_config(a.sets)
    th, sc = cfg.detection.threshold, cfg.detection.scoring
    c = cfg.compensation
    win = f"{c.batch_events}-event" if c.batch_events is not None else f"{c.window_ms:g} ms"
    parts = [
        "# Detection: compensation methods × thresholds\n",
        f"Command: `.venv/bin/python tools/compare_detection.py {' '.join(sys.argv[1:] if argv is None else argv)}`\n",
        (f"{win} windows; adaptive k_σ = {th.k_sigma:g}, k_ω = {th.k_omega_s_rad:g} s/rad, "
        f"k_v = {th.k_v_s_m:g} s/m, b = {th.bias:g}, τ ∈ [{th.tau_min:g}, {th.tau_max:g}]; fixed "
        f"b = {th.fixed_b:g}; falanga a = {th.falanga_a:g} s/rad, b = {th.falanga_b:g}; smoothing "
        f"σ = {cfg.detection.smoothing_sigma_px:g} px. P/R: object precision/recall over the windows "
        f"with an obstacle within {sc.range_m:g} m, then over all windows; false/s: unmatched "
        "detections per second; pos. err.: median track–obstacle centre distance; first det.: range "
        "of the first confirmed track on the obstacle; warning: first collision flag, seconds before "
        "the closest approach; CPU: process time of the whole run (read, sync, compensation, "
        "detection, 3D, tracking, scoring).\n"),
    ]
    for log in a.logs:
        rows = [r for r in results if r["log"] == str(log)]
        dur = rows[0]["duration_s"] if rows else math.nan
        parts.append(f"## {log.name} ({dur:.1f} s)\n\n" + table(rows))
    across = across_logs(results)
    if across:
        parts.append(across)
    if a.range_analysis:
        for log in a.logs:
            if "static" not in log.name:
                parts.append(range_analysis(str(log), "nonlinear" if "nonlinear" in methods else methods[0], a.sets))
    text = "\n".join(parts)
    print(text)
    print(f"({len(jobs)} runs in {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if a.out is not None:
        write_report(a.out, text)


if __name__ == "__main__":
    main()
