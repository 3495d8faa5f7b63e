"""`evproc report`: run the stages on one or more logs and write one report (index.md, a
self-contained index.html, the figures, every stage's CSVs and metrics, config.yaml).

Stages per log (each in its own sub-folder, written by the stage's own command code): compensate
(all methods, density tables, images), detect (when the log has events; metrics with ground
truth), detect again with the depth-motion cue (`detect_depth_cue/`, when the log has depth and a
pose stream and the configuration does not turn the cue on already), plan (open-loop replay of
the paper's tracks, when the log has a pose stream). Once per report:
the closed-loop planner benchmark for the paper's Fig. 7d (APF against roll) and Fig. 8 (two
balls). Each stage's wall time is measured for the runtime table.
"""

from __future__ import annotations

import csv
import importlib.util
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evproc.config import Config, dump_yaml
from evproc.io.atomic import atomic_output
from evproc.report.document import Document

logger = logging.getLogger(__name__)

FIG_DPI = 100
DETECT_METHOD = "nonlinear"
"""Compensation method of the report's detection stage (the paper's)."""


@dataclass
class LogSection:
    """What one log contributed: its folder (relative), tables and timings."""

    name: str
    folder: str
    timings: dict[str, float] = field(default_factory=dict)
    density_table: list[dict[str, str]] = field(default_factory=list)
    metrics: dict[str, Any] | None = None
    metrics_depth_cue: dict[str, Any] | None = None
    """Metrics of the second detection run, with the depth-motion cue (`_depth_cue_config`)."""
    notes: list[str] = field(default_factory=list)
    cue_unused: bool = False
    """The configuration turns the cue on, and the first detection run says it could not run."""


def _cue_unused_note(summary_path: Path) -> str | None:
    """Why the depth-motion cue, turned on, could not run in a detection run (its `summary.json`
    says `"depth_cue": "not usable"`; the reason from its notes), or None."""
    import json

    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    if summary.get("depth_cue") != "not usable":
        return None
    return next((n for n in summary.get("notes", []) if n.startswith("depth cue:")), "depth cue: not usable")


def _save(fig: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=FIG_DPI)


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _num(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _has_detect() -> bool:
    return importlib.util.find_spec("evproc.cli.detect") is not None


def _timed(timings: dict[str, float], stage: str, func: Callable[[], Any]) -> Any:
    t0 = time.perf_counter()
    try:
        return func()
    finally:
        timings[stage] = time.perf_counter() - t0


def _read_ground_truth(log_path: Path, cfg: Config) -> tuple[dict[str, np.ndarray], dict[int, tuple[np.ndarray, np.ndarray]]]:
    """Pose (decimated to 100 Hz) and obstacle centres over time from the log, for the figures."""
    from evproc.io.reader import open_log

    t, p, R = [], [], []
    obstacles: dict[int, tuple[list[int], list[np.ndarray]]] = {}
    last = None
    with open_log(log_path, cfg.io) as L:
        for kind, item in L.iter_streams(["odometry", "obstacles"]):
            if kind == "odometry":
                if last is None or item.t_ns - last >= 10_000_000:
                    t.append(item.t_ns)
                    p.append(item.p_world_m)
                    R.append(item.R_world_body)
                    last = item.t_ns
            else:
                for o in item.obstacles:
                    ts, cs = obstacles.setdefault(o.id, ([], []))
                    if not ts or item.t_ns - ts[-1] >= 10_000_000:
                        ts.append(item.t_ns)
                        cs.append(o.centre_world_m)
    pose = {"t_ns": np.asarray(t, np.int64), "p": np.asarray(p).reshape(-1, 3), "R": np.asarray(R).reshape(-1, 3, 3)}
    return pose, {k: (np.asarray(a, np.int64), np.asarray(b)) for k, (a, b) in obstacles.items()}


def _detection_figure(dets: list[dict[str, str]], tracks: list[dict[str, str]], pose: dict[str, np.ndarray],
                      obstacles: dict[int, tuple[np.ndarray, np.ndarray]], width: int, height: int, title: str) -> Any:  # fmt: skip
    """Fig. 6: 2D detections in the image plane; 3D track positions against ground truth (top and side)."""
    from evproc.report.figures import _figure

    fig = _figure(13, 4.2)
    t0 = pose["t_ns"][0] if len(pose["t_ns"]) else (int(dets[0]["t_ns"]) if dets else 0)
    ax = fig.add_subplot(1, 3, 1)
    if dets:
        ts = np.array([(int(d["t_ns"]) - t0) / 1e9 for d in dets])
        sc = ax.scatter([_num(d["cx_px"]) for d in dets], [_num(d["cy_px"]) for d in dets], c=ts, s=8, cmap="viridis")
        fig.colorbar(sc, ax=ax, label="time (s)")
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.set_aspect("equal")
    ax.set_title(f"(a) 2D detections ({len(dets)}), image plane", fontsize=9)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    for k, (i, j, name) in enumerate(((0, 1, "top view: x, y"), (1, 2, "side view: y, z"))):
        ax = fig.add_subplot(1, 3, 2 + k)
        if len(pose["p"]):
            ax.plot(pose["p"][:, i], pose["p"][:, j], color="tab:blue", label="UAV")
        for oid, (_t, c) in obstacles.items():
            ax.plot(c[:, i], c[:, j], ls=":", color="tab:red", label=f"ground truth {oid}")
        if tracks:
            cols = ("x_w_m", "y_w_m", "z_w_m")
            ax.scatter([_num(r[cols[i]]) for r in tracks], [_num(r[cols[j]]) for r in tracks], s=10,
                       color="tab:purple", label="tracks (3D)")  # fmt: skip
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.grid(alpha=0.3)
        ax.set_title(f"({'bc'[k]}) 3D track against ground truth, {name}", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def _fig4(log_path: Path, cfg: Config, window_index: int, dets: list[dict[str, str]], title: str) -> Any | None:
    """Fig. 4: the chosen window compensated by each method, with that window's detections drawn."""
    import cv2

    from evproc.io.reader import open_log
    from evproc.pipeline import CompensationPipeline
    from evproc.report.compensation_figures import compensation_figure, count_images

    with open_log(log_path, cfg.io) as L:
        pipe = CompensationPipeline(L, cfg.compensation)
        for res in pipe:
            if res.window.index < window_index or res.compensation is None:
                continue
            comp = res.compensation
            model = pipe.setup.calibration.model
            images = count_images(comp.results, model.width, model.height)
            dens = {m: float(r[1].density) for m, r in comp.results.items()}
            fig = compensation_figure(images, dens, title)
            mine = [d for d in dets if int(d["window"]) == res.window.index]
            for ax in fig.axes:
                for d in mine:
                    box = cv2.boxPoints(((_num(d["cx_px"]), _num(d["cy_px"])),
                                         (_num(d["width_px"]), _num(d["height_px"])), _num(d["angle_deg"])))  # fmt: skip
                    ax.plot(*np.vstack([box, box[:1]]).T, color="tab:red", lw=1.2)
            return fig
    return None


def _choose_window(dets: list[dict[str, str]]) -> int | None:
    """The window of the largest detection (the obstacle closest and clearest)."""
    if not dets:
        return None
    best = max(dets, key=lambda d: _num(d.get("area_px")) if math.isfinite(_num(d.get("area_px"))) else -1)
    return int(best["window"])


def _log_section(log_path: Path, cfg: Config, root: Path, folder: str, doc: Document, echo: Callable[[str], None]) -> LogSection:
    from evproc.cli.compensate import run_compensate
    from evproc.report.figures import density_figure, trajectory_figure

    sec = LogSection(log_path.stem, folder)
    base = root / folder if folder else root
    rel = f"{folder}/" if folder else ""
    doc.heading(1, f"Log {log_path.name}")
    echo(f"{log_path.name}: compensate")
    summary = _timed(sec.timings, "compensate", lambda: run_compensate(log_path, cfg, base / "compensate", 4, True, stdout=False))
    sec.density_table = _read_csv(base / "compensate" / "density_table.csv")
    methods = list(cfg.compensation.methods)
    doc.heading(2, "Ego-motion compensation (Table 1)")
    if sec.density_table:
        cols = list(sec.density_table[0].keys())
        doc.table(cols, [[r[c] for c in cols] for r in sec.density_table])
        _save(density_figure(sec.density_table, [m for m in methods if m in cols], f"{log_path.name}"),
              base / "fig_density.png")  # fmt: skip
        doc.image(f"{rel}fig_density.png", "Mean pixel event density per motion segment and method (higher is sharper).")
    for img in summary.get("images", [])[:2]:
        doc.image(f"{rel}compensate/{img}", f"Warped event images of one window, each method ({img}).")
    pose, obstacles = _read_ground_truth(log_path, cfg)
    dets: list[dict[str, str]] = []
    tracks: list[dict[str, str]] = []
    if _has_detect():
        from evproc.cli import detect as detect_cli

        echo(f"{log_path.name}: detect")
        _timed(sec.timings, "detect", lambda: detect_cli.run_detect(log_path, cfg, DETECT_METHOD, base / "detect", True, stdout=False))
        dets = _read_csv(base / "detect" / "detections.csv")
        tracks = _read_csv(base / "detect" / "tracks.csv")
        metrics_path = base / "detect" / "metrics.json"
        sec.cue_unused = _cue_unused_note(base / "detect" / "summary.json") is not None
        doc.heading(2, "Detection and tracking")
        doc.para(f"{len(dets)} detections, {len({r['track_id'] for r in tracks})} tracks ({DETECT_METHOD} "
                 f"compensation, {cfg.detection.threshold.method} threshold).")
        if metrics_path.exists():
            import json

            sec.metrics = json.loads(metrics_path.read_text())
            flat = _flatten(sec.metrics)
            doc.table(["metric", "value"], [[k, v] for k, v in flat.items()])
        cam = _camera_size(log_path, cfg)
        _save(_detection_figure(dets, tracks, pose, obstacles, cam[0], cam[1], log_path.name), base / "fig_detections.png")
        doc.image(f"{rel}fig_detections.png", "2D detections (a) and 3D tracks against ground truth (b, c) (the paper's Fig. 6).")
        w = _choose_window(dets)
        if w is not None:
            fig = _timed(sec.timings, "figure 4", lambda: _fig4(log_path, cfg, w, dets, f"{log_path.name}, window {w}: compensation and detections"))
            if fig is not None:
                _save(fig, base / "fig_compensation_detections.png")
                doc.image(f"{rel}fig_compensation_detections.png",
                          "One window compensated by each method, with its detections (red rectangles) (the paper's Fig. 4).")  # fmt: skip
        cue_cfg = _depth_cue_config(log_path, cfg)
        if cue_cfg is not None:
            _depth_cue_section(log_path, cue_cfg, base, rel, sec, doc, echo, pose, obstacles)
        if tracks and len(pose["t_ns"]):
            from evproc.cli.plan import _open_loop

            echo(f"{log_path.name}: plan (open loop)")
            _timed(sec.timings, "plan (open loop)", lambda: _open_loop(cfg, log_path, base / "detect" / "tracks.csv", None, "apf-rot", base / "plan", False, True, stdout=False))
            doc.heading(2, "Open-loop planner replay")
            doc.image(f"{rel}plan/commands.png", "APF with rotational force: commanded against recorded motion.")
    else:
        sec.notes.append("detection stage not available in this build")
    if len(pose["t_ns"]):
        t_s = (pose["t_ns"] - pose["t_ns"][0]) / 1e9
        _save(trajectory_figure(t_s, pose["p"], pose["R"], obstacles, log_path.name), base / "fig_trajectory.png")
        doc.heading(2, "UAV motion (Fig. 7a–c)")
        doc.image(f"{rel}fig_trajectory.png", "UAV trajectory, position and orientation against time; obstacles dotted.")
    return sec


def _depth_cue_config(log_path: Path, cfg: Config) -> Config | None:
    """`cfg` with the depth-motion cue on, for a second detection run beside the paper's; None
    when `cfg` has it on already or the log has no depth stream, depth camera calibration or pose
    stream (the cue needs them all)."""
    import dataclasses

    from evproc.io.reader import open_log

    if cfg.detection.depth_cue.enabled:
        return None
    with open_log(log_path, cfg.io) as L:
        if L.streams.get("depth") is None or L.streams.get("odometry") is None or L.depth_camera is None:
            return None
    det = dataclasses.replace(cfg.detection, depth_cue=dataclasses.replace(cfg.detection.depth_cue, enabled=True))
    return dataclasses.replace(cfg, detection=det)


def _headline(m: dict[str, Any]) -> list[Any]:
    """The comparison table's cells of one run's metrics: within-range precision and recall,
    false detections per s, median position error, first detection range, warning times."""
    near, per = m.get("object_within_range", {}), m.get("per_obstacle", {})
    warn = [v.get("collision_warning_time_before_closest_approach_s") for v in per.values()]
    return [near.get("precision"), near.get("recall"), m["object"]["false_per_s"], m["position_error_m"]["median"],
            m["first_detection_range_m"], " / ".join("–" if w is None else f"{w:.2f}" for w in warn) or "–"]


def _depth_cue_section(log_path: Path, cfg: Config, base: Path, rel: str, sec: LogSection, doc: Document,
                       echo: Callable[[str], None], pose: dict[str, np.ndarray],
                       obstacles: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
    """The detection again with the depth-motion cue (`detect --depth-cue`, beyond the paper) into
    `detect_depth_cue/`, with a table beside the paper's run and its Fig. 6."""
    import json

    from evproc.cli import detect as detect_cli

    echo(f"{log_path.name}: detect --depth-cue")
    out = base / "detect_depth_cue"
    _timed(sec.timings, "detect (depth cue)", lambda: detect_cli.run_detect(log_path, cfg, DETECT_METHOD, out, True, stdout=False))
    doc.heading(2, "Detection with the depth-motion cue")
    unused = _cue_unused_note(out / "summary.json")
    if unused is not None:  # (the run is the first one again: no table, no figure)
        doc.para(f"The depth-motion cue could not run on this log ({unused}).")
        return
    dets, tracks = _read_csv(out / "detections.csv"), _read_csv(out / "tracks.csv")
    n_depth = sum(r.get("source") == "depth" for r in dets)
    doc.para(f"The same detection with the depth-motion cue (`evproc detect --depth-cue`, beyond the paper: "
             f"depth frames that come closer than the UAV's motion explains): {len(dets)} detections "
             f"({n_depth} from depth), {len({r['track_id'] for r in tracks})} tracks.")
    if (out / "metrics.json").exists():
        sec.metrics_depth_cue = json.loads((out / "metrics.json").read_text())
        rng = sec.metrics_depth_cue["object_within_range"]["range_m"]
        cols = ["detection", f"precision (≤ {rng:g} m)", f"recall (≤ {rng:g} m)", "false/s", "position error (m)",
                "first detection (m)", "warning before closest approach (s)"]
        rows = [["the paper's", *_headline(sec.metrics)]] if sec.metrics else []
        doc.table(cols, [*rows, ["with the depth-motion cue", *_headline(sec.metrics_depth_cue)]])
    cam = _camera_size(log_path, cfg)
    _save(_detection_figure(dets, tracks, pose, obstacles, cam[0], cam[1], f"{log_path.name}, depth-motion cue"),
          base / "fig_detections_depth_cue.png")
    doc.image(f"{rel}fig_detections_depth_cue.png", "2D detections (a) and 3D tracks against ground truth (b, c), "
              "with the depth-motion cue.")


def _camera_size(log_path: Path, cfg: Config) -> tuple[int, int]:
    from evproc.io.reader import open_log

    with open_log(log_path, cfg.io) as L:
        return L.sensor_size()


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}." if not isinstance(v, dict) else f"{prefix}{k}."))
        return {k.rstrip("."): v for k, v in out.items()}
    return {prefix: d}


def _closed_loop(cfg: Config, root: Path, seeds: int, doc: Document, timings: dict[str, float]) -> None:
    from evproc.planning import PLANNERS, benchmark, summarize
    from evproc.report.plan_figures import trajectory_figure

    def run() -> tuple[list[dict[str, object]], dict]:
        from evproc.cli.common import ProgressBar

        with ProgressBar("plan closed loop") as bar:
            return benchmark(["head-on", "two-balls", "local-minimum"], list(PLANNERS), seeds, cfg.planning,
                             progress=bar.update)

    rows, examples = _timed(timings, "plan (closed loop)", run)
    doc.heading(1, "Closed-loop planner benchmark")
    doc.para(f"Kinematic UAV, {seeds} seeds per scenario and planner (SPEC §6); success = goal reached in time without collision.")
    summary = summarize(rows)
    doc.table(["scenario", "planner", "runs", "success", "collisions", "min clearance (m)", "median time to goal (s)"],
              [[s["scenario"], s["planner"], s["runs"], f"{100 * float(s['success_rate']):.0f} %", s["collisions"],
                float(s["min_clearance_m"]), float(s["median_time_to_goal_s"])] for s in summary])  # fmt: skip
    captions = {"head-on": "APF with rotational force, classical APF and roll-command against a head-on ball (Fig. 7d).",
                "two-balls": "Two balls one behind the other (Fig. 8).",
                "local-minimum": "An obstacle straight between start and goal: the classical local minimum."}  # fmt: skip
    (root / "plan-bench").mkdir(exist_ok=True)
    with (root / "plan-bench" / "metrics.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        writer.writerows(rows)
    for scen, (sc, results) in examples.items():
        _save(trajectory_figure(sc, results), root / "plan-bench" / f"trajectories_{scen}.png")
        doc.image(f"plan-bench/trajectories_{scen}.png", captions.get(scen, scen))


def build_report(logs: Sequence[Path], out: Path, cfg: Config, plan_seeds: int = 10, force: bool = False,
                 echo: Callable[[str], None] = lambda s: None) -> list[LogSection]:  # fmt: skip
    """Run every stage on `logs` and write the report folder `out` atomically."""
    from evproc.io.reader import open_log

    for log_path in logs:  # fail fast, before minutes of work, on a log that cannot be used
        with open_log(log_path, cfg.io) as L:
            L.require("events", "camera_info")
    with atomic_output(out, overwrite=force, inputs=logs) as tmp:
        tmp.mkdir()
        title = "evproc report: " + ", ".join(p.name for p in logs)
        doc = Document(title)
        names: dict[str, int] = {}
        sections = []
        for log_path in logs:
            stem = log_path.stem if log_path.suffix else log_path.name
            names[stem] = names.get(stem, 0) + 1
            folder = "" if len(logs) == 1 else (stem if names[stem] == 1 else f"{stem}_{names[stem]}")
            sections.append(_log_section(log_path, cfg, tmp, folder, doc, echo))
        timings: dict[str, float] = {}
        if plan_seeds > 0:
            echo("closed-loop planner benchmark")
            _closed_loop(cfg, tmp, plan_seeds, doc, timings)
        if len(sections) > 1:
            _combined(doc, sections, list(cfg.compensation.methods), cfg.detection.depth_cue.enabled)
        _runtime(doc, sections, timings, tmp)
        (tmp / "config.yaml").write_text(dump_yaml(cfg))
        (tmp / "index.md").write_text(doc.to_markdown())
        (tmp / "index.html").write_text(doc.to_html(tmp))
    return sections


def _combined(doc: Document, sections: list[LogSection], methods: list[str], cue_configured: bool) -> None:
    """The tables of all logs: density per segment; each detection run's headline metrics, log by
    log (the first run is the paper's unless the configuration turns the cue on)."""
    doc.heading(1, "All logs")
    rows = []
    for s in sections:
        for r in s.density_table:
            rows.append([s.name, r.get("segment"), *[r.get(m, "") for m in methods]])
    doc.table(["log", "segment", *methods], rows)
    keys = ["object.precision", "object.recall", "object.false_per_s", "position_error_m.median"]
    rows = []
    for s in sections:
        first = "the paper's" if not cue_configured else (
            "with the depth-motion cue (configured; it could not run on this log)" if s.cue_unused
            else "with the depth-motion cue (configured)")
        for label, m in ((first, s.metrics), ("with the depth-motion cue", s.metrics_depth_cue)):
            if m:
                rows.append([s.name, label, *[_flatten(m).get(k) for k in keys]])
    if rows:
        doc.table(["log", "detection", *keys], rows)


def _runtime(doc: Document, sections: list[LogSection], extra: dict[str, float], root: Path) -> None:
    from evproc.report.figures import runtime_figure

    doc.heading(1, "Runtime per stage")
    rows, bars = [], {}
    for s in sections:
        for stage, secs in s.timings.items():
            rows.append([s.name, stage, round(secs, 2)])
            bars[f"{s.name}: {stage}"] = secs
    for stage, secs in extra.items():
        rows.append(["–", stage, round(secs, 2)])
        bars[stage] = secs
    doc.table(["log", "stage", "wall time (s)"], rows)
    _save(runtime_figure(bars), root / "fig_runtime.png")
    doc.image("fig_runtime.png", "Wall time of each stage on this machine (evproc bench gives per-batch figures).")
