"""`evproc compensate LOG`: ego-motion compensation with each method, density per window and the
density table per motion segment (SPEC §3, §4, §8).

Writes into DIR (default `reports/<log name>/compensate/`, atomically; an existing DIR needs
`--force`): `density.csv` (one row per window and method), `density_table.csv` / `.md` (segment ×
method mean density and the gain over `linear` in %), `windows.csv` (per window: segment, events,
‖ω‖, speed, depth, IMU gap, skipped), `summary.json` (what was dropped, skipped or degraded, and
why), `config.yaml` (the resolved parameters) and with `--images N` `images/*.png`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click

from evproc.cli.common import io_config_from, io_options
from evproc.errors import UsageError

METHOD_NAMES = ("none", "linear", "nonlinear", "rigid")
WINDOW_COLUMNS = ("window", "t_start_ns", "t_end_ns", "segment", "log_segment", "events", "omega_norm_rad_s",
                  "speed_m_s", "depth", "imu_gap", "skipped", "rigid_degraded")
LOG_SUFFIXES = (".mcap", ".bag", ".db3")


def parse_methods(text: str) -> tuple[str, ...]:
    """`none,linear,...` → validated, de-duplicated tuple (order kept)."""
    names = [m.strip().lower() for m in text.split(",") if m.strip()]
    bad = [m for m in names if m not in METHOD_NAMES]
    if bad or not names:
        raise UsageError(f"--methods: unknown method(s) {', '.join(bad) or '(none given)'} "
                         f"(choose from {', '.join(METHOD_NAMES)})")
    return tuple(dict.fromkeys(names))


def default_out(log: Path) -> Path:
    name = log.name.rstrip("/")
    if log.suffix.lower() in LOG_SUFFIXES:
        name = log.stem
    return Path("reports") / name / "compensate"


def _fmt(v: object) -> object:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else format(v, ".9g")
    return v


@click.command("compensate")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--methods", default=None, help="Comma-separated methods (default none,linear,nonlinear,rigid).")
@click.option("--window-ms", type=float, default=None, help="Window length in ms (default 10, from the first event).")
@click.option("--batch-events", type=int, default=None, help="Windows of N events instead of --window-ms.")
@click.option("--imu-mode", type=click.Choice(["mean10", "integrate"]), default=None,
              help="mean10 (the paper, default) or integrate (gyro integrated on SO(3)).")
@click.option("--eta", type=float, default=None, help="nonlinear: factor η on the per-axis shift.")
@click.option("--gamma", type=float, default=None,
              help="nonlinear: γ (m) of the depth scaling S(D); 0 = exact per-axis warp, no depth scaling.")
@click.option("--imu-to-camera", default=None,
              help="Gyro-to-camera rotation R_CI for logs without /tf_static: identity, flu, or rx,ry,rz (rad).")
@click.option("--static-only", is_flag=True,
              help="Keep only events labelled static scene (needs /ground_truth/event_labels).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output folder (default reports/<log name>/compensate).")
@click.option("--images", type=click.IntRange(min=0), default=0, show_default=True,
              help="Write PNGs of N windows (evenly spread in time): each method's warped events side by side.")
@click.option("--config", "config_path", type=click.Path(path_type=Path), default=None,
              help="YAML configuration (its `compensation` and `io` sections); options override it.")
@click.option("--force", is_flag=True, help="Overwrite an existing output folder.")
@io_options
def compensate(log: Path, methods: str | None, window_ms: float | None, batch_events: int | None,
               imu_mode: str | None, eta: float | None, gamma: float | None, imu_to_camera: str | None,
               static_only: bool, out: Path | None, images: int, config_path: Path | None, force: bool,
               **io_kwargs: Any) -> None:
    """Compensate LOG's ego-motion with each method and write the density tables."""
    import dataclasses

    from evproc.config import Config, load_yaml
    from evproc.io.atomic import check_writable

    io_config = io_config_from(io_kwargs)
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
    if methods is not None:
        over["methods"] = parse_methods(methods)
    if imu_mode is not None:
        over["imu_mode"] = imu_mode
    if eta is not None:
        if not math.isfinite(eta):
            raise UsageError(f"--eta must be a finite number, got {eta}")
        over["eta"] = eta
    if gamma is not None:
        if not (math.isfinite(gamma) and gamma >= 0):
            raise UsageError(f"--gamma must be >= 0 (m), got {gamma}")
        over["gamma"] = gamma
    if imu_to_camera is not None:
        from evproc.pipeline import parse_imu_to_camera

        parse_imu_to_camera(imu_to_camera)  # fail before reading the log
        over["imu_to_camera"] = imu_to_camera
    if static_only:
        over["static_only"] = True
    cfg.compensation = dataclasses.replace(cfg.compensation, **over)
    out = out if out is not None else default_out(log)
    check_writable(out, force, [log])
    run_compensate(log, cfg, out, images, force)


def run_compensate(log_path: Path, cfg: Any, out: Path, n_images: int, force: bool,
                   stdout: bool = True) -> dict[str, Any]:
    """Run the pipeline on `log_path` and write every output into `out` (atomically). Returns the
    summary. `stdout=False`: the table and the "wrote" line are left to the caller (`report`, whose
    `out` is still a temporary folder); the notes on stderr stay."""
    import csv
    import dataclasses
    import json
    import time

    from evproc.cli.common import ProgressBar, log_fraction, read_report
    from evproc.compensation import density_table, density_table_markdown
    from evproc.config import dump_yaml
    from evproc.io.atomic import atomic_output
    from evproc.io.reader import open_log
    from evproc.pipeline import DENSITY_COLUMNS, CompensationPipeline, summary_lines

    start = time.perf_counter()
    with open_log(log_path, cfg.io) as L:
        pipe = CompensationPipeline(L, cfg.compensation)
        used = dataclasses.replace(cfg, compensation=pipe.cfg)
        methods = list(pipe.cfg.methods)
        with atomic_output(out, overwrite=force, inputs=[log_path]) as tmp:
            tmp.mkdir()
            table_rows: list[dict[str, object]] = []
            picker = _ImagePicker(n_images, L.start_ns, L.end_ns, tmp / "images", pipe)
            with open(tmp / "density.csv", "w", newline="") as fd, open(tmp / "windows.csv", "w", newline="") as fw:
                dens = csv.writer(fd)
                dens.writerow(DENSITY_COLUMNS)
                wins = csv.writer(fw)
                wins.writerow(WINDOW_COLUMNS)
                with ProgressBar(f"compensate {log_path.name}") as bar:
                    for res in pipe:
                        bar.update(log_fraction(L, res.window.t_end_ns))
                        for row in res.rows():
                            dens.writerow([_fmt(row[c]) for c in DENSITY_COLUMNS])
                            table_rows.append({k: row[k] for k in ("window", "segment", "method", "density")})
                        w, comp = res.window, res.compensation
                        degraded = comp is not None and "rigid" in comp.results and comp.results["rigid"][0].degraded
                        wins.writerow([_fmt(v) for v in (
                            w.index, w.t_start_ns, w.t_end_ns, res.segment, w.segment or "", len(w.events),
                            res.omega_norm_rad_s, res.speed_m_s, int(comp is not None and comp.depth_used),
                            int(w.imu_gap), res.skipped or "", int(degraded))])
                        picker.offer(res)
            table = density_table(table_rows, methods)
            with open(tmp / "density_table.csv", "w", newline="") as ft:
                cols = list(table[0].keys()) if table else ["segment", "windows", *methods]
                tw = csv.writer(ft)
                tw.writerow(cols)
                for r in table:
                    tw.writerow([_fmt(r.get(c, math.nan)) for c in cols])
            c = pipe.cfg
            win = f"{c.batch_events}-event" if c.batch_events is not None else f"{c.window_ms:g} ms"
            caption = (f"Mean pixel event density (events per pixel hit) per motion segment, {log_path.name}: "
                       f"{win} windows, {c.imu_mode}, η = {c.eta:g}, γ = {c.gamma:g} m"
                       f"{', static-scene events only' if c.static_only else ''}; gains relative to linear.\n\n")
            md = density_table_markdown(table, methods) if table else "(no windows)\n"
            (tmp / "density_table.md").write_text(caption + md)
            (tmp / "config.yaml").write_text(dump_yaml(used))
            elapsed = time.perf_counter() - start
            summary = pipe.summary()
            summary["elapsed_s"] = round(elapsed, 3)
            summary["events_per_s"] = round(pipe.stats.events / elapsed) if elapsed > 0 else None
            summary["images"] = picker.written
            (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            reader_lines = read_report(L)
    # after the move into place: report
    st = pipe.stats
    head = (f"{log_path}: {st.windows} windows ({win}), {st.events} events compensated with "
            f"{', '.join(methods)} in {elapsed:.1f} s ({st.events / max(elapsed, 1e-9) / 1e6:.2f} Mev/s)")
    for line in [head, *summary_lines(summary, pipe.cfg), *reader_lines]:
        click.echo(f"evproc: compensate: {line}", err=True)
    if not stdout:
        return summary
    click.echo(md, nl=False)
    click.echo(f"wrote {out}/ (density.csv, density_table.csv, density_table.md, windows.csv, summary.json, "
               f"config.yaml{f', {len(picker.written)} images' if picker.written else ''})")
    return summary


class _ImagePicker:
    """Picks up to `n` compensated windows evenly spread over the log's time and writes their PNGs."""

    def __init__(self, n: int, start_ns: int, end_ns: int, folder: Path, pipe: Any) -> None:
        span = max(end_ns - start_ns, 1)
        self.targets = [start_ns + int((k + 0.5) * span / n) for k in range(n)] if n else []
        self.folder = folder
        self.pipe = pipe
        self.written: list[str] = []

    def offer(self, res: Any) -> None:
        if not self.targets or res.compensation is None or len(res.window.events) == 0:
            return
        if res.window.t_end_ns < self.targets[0]:
            return
        while self.targets and self.targets[0] <= res.window.t_end_ns:
            self.targets.pop(0)
        from evproc.report.compensation_figures import compensation_figure, count_images, save_png

        model = self.pipe.setup.calibration.model
        comp = res.compensation
        imgs = count_images(comp.results, model.width, model.height)
        dens = {m: met.density for m, (_, met) in comp.results.items()}
        w = res.window
        omega = f", |ω| {res.omega_norm_rad_s:.2f} rad/s" if math.isfinite(res.omega_norm_rad_s) else ""
        title = (f"window {w.index} ({res.segment}), t = {(w.t_end_ns - self.pipe.log.start_ns) * 1e-9:.3f} s, "
                 f"{len(w.events)} events{omega}")
        self.folder.mkdir(exist_ok=True)
        name = f"window_{w.index:06d}_{res.segment}.png"
        save_png(compensation_figure(imgs, dens, title), self.folder / name)
        self.written.append(f"images/{name}")
