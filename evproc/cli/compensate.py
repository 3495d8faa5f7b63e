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
def compensate(log: Path, force: bool, **options: Any) -> None:
    """Compensate LOG's ego-motion with each method and write the density tables."""
    from evproc.io.atomic import check_writable

    cfg, out, images = compensate_settings(log, **options)
    check_writable(out, force, [log])
    run_compensate(log, cfg, out, images, force)


def compensate_settings(log: Path, methods: str | None, window_ms: float | None, batch_events: int | None,
                        imu_mode: str | None, eta: float | None, gamma: float | None, imu_to_camera: str | None,
                        static_only: bool, out: Path | None, images: int, config_path: Path | None,
                        **io_kwargs: Any) -> tuple[Any, Path, int]:
    """The command's options (but `--force`) → (resolved `Config`, output folder, images); bad ones
    raise `UsageError` or `InputError` before anything is read."""
    import dataclasses

    from evproc.config import Config, load_yaml

    cfg = load_yaml(config_path) if config_path is not None else Config()
    cfg.io = with_io_options(cfg.io, io_config_from(io_kwargs))
    over: dict[str, Any] = window_options(window_ms, batch_events)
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
    return cfg, out if out is not None else default_out(log), images


class _CompensateOutput(RunOutput):
    """One compensation run's output folder (`common.RunOutput`)."""

    def __init__(self, log_path: Path, out: Path, force: bool, cfg: Any, n_images: int, L: Any, pipe: Any) -> None:
        from evproc.pipeline import DENSITY_COLUMNS

        super().__init__(log_path, out, force, {"density.csv": DENSITY_COLUMNS, "windows.csv": WINDOW_COLUMNS})
        self.cfg = cfg
        self.methods = list(pipe.cfg.methods)
        self.picker = _ImagePicker(n_images, L.start_ns, L.end_ns, self.tmp / "images", pipe)
        self.table_rows: list[dict[str, object]] = []
        self.md = ""

    def add(self, res: Any) -> None:
        """The rows (and image, if picked) of one `WindowResult`."""
        from evproc.pipeline import DENSITY_COLUMNS

        for row in res.rows():
            self.csv["density.csv"].writerow([_fmt(row[c]) for c in DENSITY_COLUMNS])
            self.table_rows.append({k: row[k] for k in ("window", "segment", "method", "density")})
        w, comp = res.window, res.compensation
        degraded = comp is not None and "rigid" in comp.results and comp.results["rigid"][0].degraded
        self.csv["windows.csv"].writerow([_fmt(v) for v in (
            w.index, w.t_start_ns, w.t_end_ns, res.segment, w.segment or "", len(w.events),
            res.omega_norm_rad_s, res.speed_m_s, int(comp is not None and comp.depth_used),
            int(w.imu_gap), res.skipped or "", int(degraded))])
        self.picker.offer(res)

    def finish(self, L: Any, pipe: Any, elapsed_s: float, shared_by: int = 1) -> dict[str, Any]:
        """Write the tables, config and summary, move the folder into place; → the summary.
        `shared_by`: runs that shared this one's read of the log (`SharedPass`)."""
        import csv
        import json

        from evproc.compensation import density_table, density_table_markdown

        def write() -> dict[str, Any]:
            methods, tmp = self.methods, self.tmp
            table = density_table(self.table_rows, methods)
            with open(tmp / "density_table.csv", "w", newline="") as ft:
                cols = list(table[0].keys()) if table else ["segment", "windows", *methods]
                tw = csv.writer(ft)
                tw.writerow(cols)
                for r in table:
                    tw.writerow([_fmt(r.get(c, math.nan)) for c in cols])
            c = pipe.cfg
            caption = (f"Mean pixel event density (events per pixel hit) per motion segment, {self.log_path.name}: "
                       f"{window_text(c)} windows, {c.imu_mode}, η = {c.eta:g}, γ = {c.gamma:g} m"
                       f"{', static-scene events only' if c.static_only else ''}; gains relative to linear.\n\n")
            self.md = density_table_markdown(table, methods) if table else "(no windows)\n"
            (tmp / "density_table.md").write_text(caption + self.md)
            (tmp / "config.yaml").write_text(run_config_yaml(self.cfg, pipe.cfg, self.cfg.compensation.methods))
            summary = pipe.summary()
            summary["elapsed_s"] = round(elapsed_s, 3)
            summary["events_per_s"] = round(pipe.stats.events / elapsed_s) if elapsed_s > 0 else None
            if shared_by > 1:
                summary["read_shared_by"] = shared_by
            summary["images"] = self.picker.written
            (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            return summary

        return self.commit(write)

    def lines(self, pipe: Any, summary: dict[str, Any], reader_lines: list[str]) -> tuple[list[str], list[str]]:
        """The finished run's lines: (stderr, stdout)."""
        from evproc.pipeline import summary_lines

        st, elapsed = pipe.stats, summary["elapsed_s"]
        head = (f"{self.log_path}: {st.windows} windows ({window_text(pipe.cfg)}), {st.events} events compensated "
                f"with {', '.join(self.methods)} in {elapsed:.1f} s ({st.events / max(elapsed, 1e-9) / 1e6:.2f} "
                f"Mev/s{shared_note(summary)})")
        err = [f"evproc: compensate: {line}" for line in [head, *summary_lines(summary, pipe.cfg), *reader_lines]]
        images = summary["images"]
        wrote = (f"wrote {self.out}/ (density.csv, density_table.csv, density_table.md, windows.csv, summary.json, "
                 f"config.yaml{f', {len(images)} images' if images else ''})")
        return err, [self.md.rstrip("\n"), wrote]


def run_compensate(log_path: Path, cfg: Any, out: Path, n_images: int, force: bool,
                   stdout: bool = True) -> dict[str, Any]:
    """Run the pipeline on `log_path` and write every output into `out` (atomically). Returns the
    summary. `stdout=False`: the table and the "wrote" line are left to the caller (`report`, whose
    `out` is still a temporary folder); the notes on stderr stay."""
    from evproc.cli.common import run_one

    return run_one(log_path, _stage_run(log_path, cfg, out, n_images, force), f"compensate {log_path.name}",
                   lambda res: res.window.t_end_ns, stdout)


def _stage_run(log_path: Path, cfg: Any, out: Path, n_images: int, force: bool) -> Any:
    from evproc.cli.common import StageRun
    from evproc.pipeline import CompensationPipeline

    return StageRun(cfg.io, pipeline=lambda L: CompensationPipeline(L, cfg.compensation),
                    output=lambda L, pipe: _CompensateOutput(log_path, out, force, cfg, n_images, L, pipe),
                    read_ahead=cfg.compensation.read_ahead_process)


def run_compensate_shared(log_path: Path, runs: list[tuple[Any, Path, int]]) -> list[Outcome]:
    """Several compensation runs (config, new output folder, images) on one log, from one read of
    it where their windows are the same (`common.run_shared`); the runs must have the same `io`
    configuration. → per run its `Outcome`."""
    from evproc.cli.common import run_shared

    return run_shared(log_path, [_stage_run(log_path, cfg, out, n, False) for cfg, out, n in runs])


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
