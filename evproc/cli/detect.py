"""`evproc detect LOG`: detection and 3D tracking of dynamic obstacles, ground-truth metrics
(SPEC §5, §8).

Writes into DIR (default `reports/<log name>/detect/`, atomically; an existing DIR needs `--force`):
`detections.csv` (one row per detection), `tracks.csv` (one row per confirmed track per window),
`tracks/track_<id>.tum` (TUM trajectories `t x y z 0 0 0 1`, seconds, W), `summary.json` (counts:
reader drops, windows without depth or pose, tracks born/died; notes), `config.yaml` (resolved
parameters) and, when the log has ground truth (/ground_truth/event_labels), `metrics.json`.
`t_ns` of every row is the window's end, the time the compensated image refers to.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click

from evproc.cli.common import io_config_from, io_options
from evproc.errors import UsageError

METHOD_NAMES = ("none", "linear", "nonlinear", "rigid")
THRESHOLD_NAMES = ("adaptive", "fixed", "falanga")
LOG_SUFFIXES = (".mcap", ".bag", ".db3")


def default_out(log: Path) -> Path:
    name = log.name.rstrip("/")
    if log.suffix.lower() in LOG_SUFFIXES:
        name = log.stem
    return Path("reports") / name / "detect"


def _fmt(v: object) -> object:
    """CSV cell: floats to 9 significant digits, None empty, booleans 0/1."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else format(v, ".9g")
    return v


@click.command("detect")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--method", default="nonlinear", show_default=True,
              help="Ego-motion compensation before detection: none, linear, nonlinear or rigid.")
@click.option("--threshold", "threshold", default=None,
              help="Threshold on the mean-timestamp image: adaptive, fixed or falanga (default from the "
                   "config: adaptive).")
@click.option("--window-ms", type=float, default=None, help="Window length in ms (default 10).")
@click.option("--batch-events", type=int, default=None, help="Windows of N events instead of --window-ms.")
@click.option("--imu-to-camera", default=None,
              help="Gyro-to-camera rotation R_CI for logs without /tf_static: identity, flu, or rx,ry,rz (rad).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output folder (default reports/<log name>/detect).")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="YAML configuration (its `compensation`, `detection` and `io` sections); options override it.")
@click.option("--depth-cue/--no-depth-cue", "depth_cue", default=None,
              help="Also detect what comes closer faster than the static scene in the depth images "
                   "(beyond the paper; default from the config: off).")
@click.option("--force", is_flag=True, help="Overwrite an existing output folder.")
@io_options
def detect(log: Path, method: str, threshold: str | None, window_ms: float | None, batch_events: int | None,
           imu_to_camera: str | None, out: Path | None, config_path: Path | None, depth_cue: bool | None,
           force: bool, **io_kwargs: Any) -> None:
    """Detect and track LOG's dynamic obstacles; score them when the log has ground truth."""
    import dataclasses

    from evproc.config import Config, load_yaml
    from evproc.io.atomic import check_writable

    io_config = io_config_from(io_kwargs)
    method = method.strip().lower()
    if method not in METHOD_NAMES:
        raise UsageError(f"--method: unknown method {method!r} (choose from {', '.join(METHOD_NAMES)})")
    if threshold is not None:
        threshold = threshold.strip().lower()
        if threshold not in THRESHOLD_NAMES:
            raise UsageError(f"--threshold: unknown threshold {threshold!r} (choose from {', '.join(THRESHOLD_NAMES)})")
    cfg = load_yaml(config_path) if config_path is not None else Config()
    if any(v for v in vars(io_config).values()):
        cfg.io = io_config
    over: dict[str, Any] = {}
    if window_ms is not None and batch_events is not None:
        raise UsageError("give --window-ms or --batch-events, not both")
    if window_ms is not None:
        if not (math.isfinite(window_ms) and window_ms > 0):
            raise UsageError(f"--window-ms must be > 0, got {window_ms}")
        over.update(window_ms=window_ms, batch_events=None)
    if batch_events is not None:
        if batch_events <= 0:
            raise UsageError(f"--batch-events must be > 0, got {batch_events}")
        over["batch_events"] = batch_events
    if imu_to_camera is not None:
        from evproc.pipeline import parse_imu_to_camera

        parse_imu_to_camera(imu_to_camera)  # fail before reading the log
        over["imu_to_camera"] = imu_to_camera
    cfg.compensation = dataclasses.replace(cfg.compensation, **over)
    if threshold is not None:
        cfg.detection = dataclasses.replace(
            cfg.detection, threshold=dataclasses.replace(cfg.detection.threshold, method=threshold))
    if depth_cue is not None:
        cfg.detection = dataclasses.replace(
            cfg.detection, depth_cue=dataclasses.replace(cfg.detection.depth_cue, enabled=depth_cue))
    out = out if out is not None else default_out(log)
    check_writable(out, force, [log])
    run_detect(log, cfg, method, out, force)


def run_detect(log_path: Path, cfg: Any, method: str, out: Path, force: bool, stdout: bool = True) -> dict[str, Any]:
    """Run the detection pipeline on `log_path` and write every output into `out` (atomically).

    Returns the summary (with `metrics` when the log has ground truth). `stdout=False`: the metrics
    and "wrote" lines are left to the caller (`report`); the notes on stderr stay."""
    import csv
    import dataclasses
    import json
    import time

    from evproc.cli.common import ProgressBar, log_fraction, read_report
    from evproc.config import dump_yaml
    from evproc.io.atomic import atomic_output
    from evproc.io.reader import open_log
    from evproc.pipeline import DetectionPipeline, summary_lines
    from evproc.tracking import DETECTION_COLUMNS, TRACK_COLUMNS, tum_line

    start = time.perf_counter()
    with open_log(log_path, cfg.io) as L:
        pipe = DetectionPipeline(L, cfg.compensation, cfg.detection, method)
        used = dataclasses.replace(cfg, compensation=pipe.cfg)
        with atomic_output(out, overwrite=force, inputs=[log_path]) as tmp:
            tmp.mkdir()
            (tmp / "tracks").mkdir()
            tum = _TumWriter(tmp / "tracks")
            n_track_rows = 0
            with open(tmp / "detections.csv", "w", newline="") as fd, \
                    open(tmp / "tracks.csv", "w", newline="") as ft:
                dets = csv.writer(fd)
                dets.writerow(DETECTION_COLUMNS)
                trks = csv.writer(ft)
                trks.writerow(TRACK_COLUMNS)
                with ProgressBar(f"detect {log_path.name}") as bar:
                    for res in pipe:
                        bar.update(log_fraction(L, res.compensation.window.t_end_ns))
                        wp = res.perception
                        if wp is None:
                            continue
                        for row in wp.detection_rows():
                            dets.writerow([_fmt(row[c]) for c in DETECTION_COLUMNS])
                        for row in wp.track_rows():
                            trks.writerow([_fmt(row[c]) for c in TRACK_COLUMNS])
                            n_track_rows += 1
                        tum.add(wp.tracks, tum_line)
            tum.close()
            (tmp / "config.yaml").write_text(dump_yaml(used))
            metrics = pipe.metrics()
            if metrics is not None:
                (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
            elapsed = time.perf_counter() - start
            summary = pipe.summary()
            summary["elapsed_s"] = round(elapsed, 3)
            duration_s = (L.end_ns - L.start_ns) * 1e-9
            summary["log_duration_s"] = round(duration_s, 3)
            summary["real_time_factor"] = round(duration_s / elapsed, 2) if elapsed > 0 else None
            summary["track_rows"] = n_track_rows
            summary["track_files"] = tum.files
            (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            reader_lines = read_report(L)
    st, ps = pipe.stats, pipe.compensation.stats
    c = pipe.cfg
    win = f"{c.batch_events}-event" if c.batch_events is not None else f"{c.window_ms:g} ms"
    head = (f"{log_path}: {ps.windows} windows ({win}), {ps.events} events, {pipe.method} + "
            f"{cfg.detection.threshold.method}: {st.detections} detections ({st.detections_3d} in 3D), "
            f"{st.tracks_born} tracks born, {st.tracks_died} died, {pipe.summary()['tracks_alive_at_end']} alive at "
            f"the end; {st.collision_windows} windows with a collision warning; "
            f"{elapsed:.1f} s ({summary['real_time_factor']}x real time)")
    lines = [head, *(ln for ln in summary_lines(summary, pipe.cfg)
                     if not ln.startswith("no /ground_truth/segment"))]  # segments: compensate's tables
    if st.windows_without_depth:
        lines.append(f"{st.windows_without_depth} of {st.windows_detected} windows had no depth frame "
                     "(no 3D there, tracks coasted)")
    if st.windows_without_pose:
        lines.append(f"{st.windows_without_pose} windows had no pose (no 3D there)")
    if st.events_unlabelled:
        lines.append(f"{st.events_unlabelled} events had no label message (not scored)")
    lines += reader_lines
    for line in dict.fromkeys(lines):  # the pipeline's notes may repeat the compensation ones
        click.echo(f"evproc: detect: {line}", err=True)
    summary["metrics"] = metrics
    if not stdout:
        return summary
    if metrics is not None:
        click.echo(metrics_line(metrics))
    files = "detections.csv, tracks.csv, tracks/*.tum, summary.json, config.yaml"
    click.echo(f"wrote {out}/ ({files}{', metrics.json' if metrics is not None else ''})")
    return summary


class _TumWriter:
    """One TUM file per track (`track_<id>.tum`): lines are kept while the track is alive and
    appended to its file when it ends (or every `flush_lines`), so neither memory nor open files
    grow with the log."""

    def __init__(self, folder: Path, flush_lines: int = 500) -> None:
        self.folder = folder
        self.flush_lines = flush_lines
        self.lines: dict[int, list[str]] = {}
        self.seen: set[int] = set()

    def _flush(self, track_id: int) -> None:
        lines = self.lines.pop(track_id)
        with open(self.folder / f"track_{track_id}.tum", "a") as f:
            f.write("\n".join(lines) + "\n")

    def add(self, tracks: Any, line: Any) -> None:
        alive = set()
        for s in tracks:
            alive.add(s.track_id)
            self.seen.add(s.track_id)
            buf = self.lines.setdefault(s.track_id, [])
            buf.append(line(s))
            if len(buf) >= self.flush_lines:
                self._flush(s.track_id)
        for k in [k for k in self.lines if k not in alive]:
            self._flush(k)

    def close(self) -> None:
        for k in list(self.lines):
            self._flush(k)

    @property
    def files(self) -> int:
        return len(self.seen)


def metrics_line(m: dict[str, Any]) -> str:
    """One line of the headline metrics."""

    def f(v: Any, d: int = 2) -> str:
        return "–" if v is None else f"{v:.{d}f}"

    ev, ob, near = m["event"], m["object"], m["object_within_range"]
    return (f"event P/R/F1 {f(ev['precision'])}/{f(ev['recall'])}/{f(ev['f1'])}; object P/R "
            f"{f(ob['precision'])}/{f(ob['recall'])}, within {near['range_m']:g} m "
            f"{f(near['precision'])}/{f(near['recall'])}; {f(ob['false_per_s'])} false/s; position error "
            f"median {f(m['position_error_m']['median'])} m; first detection at "
            f"{f(m['first_detection_range_m'])} m; {m['windows']} windows")
