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

from evproc.cli.common import (
    Outcome,
    RunOutput,
    io_config_from,
    io_options,
    run_config_yaml,
    shared_note,
    window_options,
    window_text,
    with_io_options,
)
from evproc.errors import UsageError

METHOD_NAMES = ("none", "linear", "nonlinear", "rigid")
THRESHOLD_NAMES = ("adaptive", "fixed", "falanga")
DEFAULT_METHOD = "nonlinear"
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
@click.option("--method", default=None,
              help="Ego-motion compensation before detection: none, linear, nonlinear or rigid (default: "
                   "the config's `compensation.methods` when it names one, as a detect run's config.yaml "
                   "does; else nonlinear).")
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
def detect(log: Path, force: bool, **options: Any) -> None:
    """Detect and track LOG's dynamic obstacles; score them when the log has ground truth."""
    from evproc.io.atomic import check_writable

    cfg, method, out = detect_settings(log, **options)
    check_writable(out, force, [log])
    run_detect(log, cfg, method, out, force)


def detect_settings(log: Path, method: str | None, threshold: str | None, window_ms: float | None,
                    batch_events: int | None, imu_to_camera: str | None, out: Path | None, config_path: Path | None,
                    depth_cue: bool | None, **io_kwargs: Any) -> tuple[Any, str, Path]:
    """The command's options (but `--force`) → (resolved `Config`, method, output folder); bad ones
    raise `UsageError` or `InputError` before anything is read."""
    import dataclasses

    from evproc.config import Config, load_yaml

    io_config = io_config_from(io_kwargs)
    if method is not None:
        method = method.strip().lower()
        if method not in METHOD_NAMES:
            raise UsageError(f"--method: unknown method {method!r} (choose from {', '.join(METHOD_NAMES)})")
    if threshold is not None:
        threshold = threshold.strip().lower()
        if threshold not in THRESHOLD_NAMES:
            raise UsageError(f"--threshold: unknown threshold {threshold!r} (choose from {', '.join(THRESHOLD_NAMES)})")
    cfg = load_yaml(config_path) if config_path is not None else Config()
    cfg.io = with_io_options(cfg.io, io_config)
    if method is None:  # a config with one method (a detect run's config.yaml) names it
        methods = cfg.compensation.methods
        method = methods[0] if len(methods) == 1 else DEFAULT_METHOD
    over: dict[str, Any] = window_options(window_ms, batch_events)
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
    return cfg, method, out if out is not None else default_out(log)


class _DetectOutput(RunOutput):
    """One detection run's output folder (`common.RunOutput`)."""

    def __init__(self, log_path: Path, out: Path, force: bool, cfg: Any, method: str) -> None:
        from evproc.tracking import DETECTION_COLUMNS, TRACK_COLUMNS

        super().__init__(log_path, out, force, {"detections.csv": DETECTION_COLUMNS, "tracks.csv": TRACK_COLUMNS},
                         dirs=("tracks",))
        self.cfg = cfg
        self.method = method  # as asked (`run_config_yaml`)
        self.tum = _TumWriter(self.tmp / "tracks")
        self.track_rows = 0

    def add(self, res: Any) -> None:
        """The rows of one `DetectionWindowResult`."""
        from evproc.tracking import DETECTION_COLUMNS, TRACK_COLUMNS, tum_line

        wp = res.perception
        if wp is None:
            return
        for row in wp.detection_rows():
            self.csv["detections.csv"].writerow([_fmt(row[c]) for c in DETECTION_COLUMNS])
        for row in wp.track_rows():
            self.csv["tracks.csv"].writerow([_fmt(row[c]) for c in TRACK_COLUMNS])
            self.track_rows += 1
        self.tum.add(wp.tracks, tum_line)

    def finish(self, L: Any, pipe: Any, elapsed_s: float, shared_by: int = 1) -> dict[str, Any]:
        """Write config, metrics and summary, move the folder into place; → the summary (with
        `metrics`). `shared_by`: runs that shared this one's read of the log (`SharedPass`)."""
        import json

        def write() -> dict[str, Any]:
            self.tum.close()
            (self.tmp / "config.yaml").write_text(run_config_yaml(self.cfg, pipe.cfg, (self.method,)))
            metrics = pipe.metrics()
            if metrics is not None:
                (self.tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
            summary = pipe.summary()
            summary["elapsed_s"] = round(elapsed_s, 3)
            duration_s = (L.end_ns - L.start_ns) * 1e-9
            summary["log_duration_s"] = round(duration_s, 3)
            summary["real_time_factor"] = round(duration_s / elapsed_s, 2) if elapsed_s > 0 else None
            if shared_by > 1:
                summary["read_shared_by"] = shared_by
            summary["track_rows"] = self.track_rows
            summary["track_files"] = self.tum.files
            (self.tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            return {**summary, "metrics": metrics}

        return self.commit(write)

    def lines(self, pipe: Any, summary: dict[str, Any], reader_lines: list[str]) -> tuple[list[str], list[str]]:
        """The finished run's lines: (stderr, stdout)."""
        return _report_lines(self.log_path, self.cfg, pipe, summary, reader_lines), _result_lines(summary, self.out)


def _report_lines(log_path: Path, cfg: Any, pipe: Any, summary: dict[str, Any], reader_lines: list[str]) -> list[str]:
    """The run's lines for stderr: the head line, what was skipped or degraded, the reader's drops."""
    from evproc.pipeline import summary_lines

    st, ps = pipe.stats, pipe.compensation.stats
    head = (f"{log_path}: {ps.windows} windows ({window_text(pipe.cfg)}), {ps.events} events, {pipe.method} + "
            f"{cfg.detection.threshold.method}: {st.detections} detections ({st.detections_3d} in 3D), "
            f"{st.tracks_born} tracks born, {st.tracks_died} died, {summary['tracks_alive_at_end']} alive at "
            f"the end; {st.collision_windows} windows with a collision warning; "
            f"{summary['elapsed_s']:.1f} s ({summary['real_time_factor']}x real time{shared_note(summary)})")
    lines = [head, *(ln for ln in summary_lines(summary, pipe.cfg)
                     if not ln.startswith("no /ground_truth/segment"))]  # segments: compensate's tables
    if st.windows_without_depth and "depth" in pipe.compensation.setup.kinds:  # (else a note says there is none)
        lines.append(f"{st.windows_without_depth} of {st.windows_detected} windows had no depth frame "
                     "(no 3D there, tracks coasted)")
    if st.windows_without_pose:
        lines.append(f"{st.windows_without_pose} windows had no pose (no 3D there)")
    if st.windows_without_uav_velocity:
        lines.append(f"{st.windows_without_uav_velocity} windows had no UAV velocity (no collision test there)")
    if st.events_unlabelled:
        lines.append(f"{st.events_unlabelled} events had no label message (not scored)")
    lines += reader_lines
    return [f"evproc: detect: {line}" for line in dict.fromkeys(lines)]  # the notes may repeat


def _result_lines(summary: dict[str, Any], out: Path) -> list[str]:
    """The run's lines for stdout: the headline metrics and what was written."""
    metrics = summary["metrics"]
    files = "detections.csv, tracks.csv, tracks/*.tum, summary.json, config.yaml"
    return ([metrics_line(metrics)] if metrics is not None else []) + [
        f"wrote {out}/ ({files}{', metrics.json' if metrics is not None else ''})"]


def run_detect(log_path: Path, cfg: Any, method: str, out: Path, force: bool, stdout: bool = True) -> dict[str, Any]:
    """Run the detection pipeline on `log_path` and write every output into `out` (atomically).

    Returns the summary (with `metrics` when the log has ground truth). `stdout=False`: the metrics
    and "wrote" lines are left to the caller (`report`); the notes on stderr stay."""
    from evproc.cli.common import run_one

    return run_one(log_path, _stage_run(log_path, cfg, method, out, force), f"detect {log_path.name}",
                   lambda res: res.compensation.window.t_end_ns, stdout)


def _stage_run(log_path: Path, cfg: Any, method: str, out: Path, force: bool) -> Any:
    from evproc.cli.common import StageRun
    from evproc.pipeline import DetectionPipeline

    return StageRun(cfg.io, pipeline=lambda L: DetectionPipeline(L, cfg.compensation, cfg.detection, method),
                    output=lambda L, pipe: _DetectOutput(log_path, out, force, cfg, method),
                    read_ahead=cfg.compensation.read_ahead_process)


def run_detect_shared(log_path: Path, runs: list[tuple[Any, str, Path]]) -> list[Outcome]:
    """Several detection runs (config, method, new output folder) on one log, from one read of it
    where their windows are the same (`common.run_shared`); the runs must have the same `io`
    configuration. → per run its `Outcome`."""
    from evproc.cli.common import run_shared

    return run_shared(log_path, [_stage_run(log_path, cfg, method, out, False) for cfg, method, out in runs])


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
