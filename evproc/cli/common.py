"""Options and helpers shared by the commands (no heavy imports here)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import click

from evproc.config import IoConfig


def io_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Topic overrides and polarity fix; the command receives them as `io_config: IoConfig`."""
    options = [
        click.option("--events-topic", default=None, help="Events topic (default: found by message type)."),
        click.option("--imu-topic", default=None, help="IMU topic."),
        click.option("--depth-topic", default=None, help="Depth image topic."),
        click.option("--camera-info-topic", default=None, help="CameraInfo topic of the event camera."),
        click.option("--odometry-topic", default=None, help="Odometry or PoseStamped topic."),
        click.option("--polarity-inverted", is_flag=True, help="Invert polarity (Gazebo DVS plugin logs)."),
        click.option(
            "--camera", "camera_file", default=None, type=click.Path(),
            help="Event camera calibration YAML (width, height, K, D) for logs without CameraInfo.",
        ),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def io_config_from(kwargs: dict[str, Any]) -> IoConfig:
    """Pop the `io_options` values from a command's kwargs into an `IoConfig`."""
    return IoConfig(
        events_topic=kwargs.pop("events_topic"),
        imu_topic=kwargs.pop("imu_topic"),
        depth_topic=kwargs.pop("depth_topic"),
        camera_info_topic=kwargs.pop("camera_info_topic"),
        odometry_topic=kwargs.pop("odometry_topic"),
        polarity_inverted=kwargs.pop("polarity_inverted"),
        camera_file=kwargs.pop("camera_file"),
    )


def with_io_options(cfg_io: IoConfig, given: IoConfig) -> IoConfig:
    """The configuration's `io` section with the options given on the command line (those set:
    each replaces its own key, not the whole section), and the camera file as an absolute path,
    so that the `config.yaml` written reproduces the run from any folder."""
    import dataclasses
    from pathlib import Path

    over = {k: v for k, v in vars(given).items() if v is not None and v is not False}
    io = dataclasses.replace(cfg_io, **over)
    if io.camera_file:
        try:
            camera = Path(io.camera_file).expanduser().resolve()
        except RuntimeError:  # a loop of symbolic links
            from evproc.errors import InputError

            raise InputError("is a symbolic link that cannot be followed (a loop of links)",
                             io.camera_file) from None
        io = dataclasses.replace(io, camera_file=str(camera))
    return io


def window_options(window_ms: float | None, batch_events: int | None) -> dict[str, Any]:
    """`--window-ms` / `--batch-events` → the compensation keys they set (`UsageError` outside
    `config.WINDOW_MS_RANGE` / `BATCH_EVENTS_RANGE`, or both given)."""
    import math

    from evproc.config import BATCH_EVENTS_RANGE, WINDOW_MS_RANGE
    from evproc.errors import UsageError

    if window_ms is not None and batch_events is not None:
        raise UsageError("give --window-ms or --batch-events, not both")
    if window_ms is not None:
        lo, hi = WINDOW_MS_RANGE
        if not (math.isfinite(window_ms) and lo <= window_ms <= hi):
            raise UsageError(f"--window-ms must be in [{lo:g}, {hi:g}], got {window_ms}")
        return {"window_ms": window_ms, "batch_events": None}
    if batch_events is not None:
        lo, hi = BATCH_EVENTS_RANGE
        if not lo <= batch_events <= hi:
            raise UsageError(f"--batch-events must be in [{lo}, {hi}], got {batch_events}")
        return {"batch_events": batch_events}
    return {}


def run_config_yaml(cfg: Any, used: Any, methods: tuple[str, ...]) -> str:
    """A run's `config.yaml`: `cfg` with the compensation section the pipeline `used` (resolved),
    but the `methods` asked for: a log without IMU runs `none` alone, which must not be pinned
    for a rerun on another log."""
    import dataclasses

    from evproc.config import dump_yaml

    return dump_yaml(dataclasses.replace(cfg, compensation=dataclasses.replace(used, methods=tuple(methods))))


def read_report(log: Any) -> list[str]:
    """Lines saying what the reader dropped, repaired or could not read (empty when nothing)."""
    st = log.stats
    lines = []
    if st.events_outside_sensor:
        w, h = log.sensor_size()
        lines.append(f"dropped {st.events_outside_sensor} events outside the {w}x{h} sensor")
    if st.packet_events_out_of_bounds:
        lines.append(f"the packet decoder dropped {st.packet_events_out_of_bounds} events outside the packets' width x height")
    if st.packet_clock_jumps:
        lines.append(f"repaired {st.packet_clock_jumps} time jumps between driver packets (missed wraps, counter resets)")
    if st.events_unsorted_messages:
        lines.append(f"sorted {st.events_unsorted_messages} event messages whose events were out of time order")
    if st.empty_event_messages:
        lines.append(f"{st.empty_event_messages} event messages were empty")
    for topic, n in st.undecodable_messages.items():
        lines.append(f"skipped {n} undecodable messages on {topic}")
    if log.damage:  # its text was a warning when found: not said twice
        lines.append("damaged log: parts of it could not be read (the warning above)")
    return lines


# --- progress --------------------------------------------------------------------------------------
_QUIET = False


def set_quiet(quiet: bool) -> None:
    """`evproc --quiet`: no progress bars."""
    global _QUIET
    _QUIET = quiet


class ProgressBar:
    """`label [######........]  42 %  3 s detail` on one line of stderr, redrawn at most 10 times a
    second, ended with a newline by `close()`. Drawn only when the stream is a terminal and
    `--quiet` was not given (logs and captured output stay clean); with `lines_off_terminal`, a
    stream that is not a terminal gets a line per 5 % instead (the sweep's log). Use as a context
    manager; `update(fraction, detail)`."""

    def __init__(self, label: str, stream: TextIO | None = None, width: int = 30,
                 lines_off_terminal: bool = False) -> None:  # fmt: skip
        self.label, self.width = label, width
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.enabled = not _QUIET and (self.tty or lines_off_terminal)
        self.t0 = time.perf_counter()
        self._drawn_at = -1.0
        self._fraction = 0.0
        self._detail = ""
        self._step = -1  # off a terminal: the last 5 % step written
        self._written: tuple[float, str] | None = None  # and what that line showed

    def update(self, fraction: float, detail: str = "") -> None:
        self._fraction = min(max(float(fraction), 0.0), 1.0)
        self._detail = detail
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty:
            if now - self._drawn_at >= 0.1:
                self._draw(now)
        elif int(20 * self._fraction) != self._step:
            self._step = int(20 * self._fraction)
            self._write_line(now)

    def _text(self, now: float) -> str:
        fill = int(self.width * self._fraction)
        text = (f"{self.label} [{'#' * fill}{'.' * (self.width - fill)}] "
                f"{100 * self._fraction:3.0f} % {now - self.t0:4.0f} s")
        return f"{text} {self._detail}" if self._detail else text

    def _draw(self, now: float) -> None:
        self.stream.write("\r" + self._text(now))
        self.stream.flush()
        self._drawn_at = now

    def _write_line(self, now: float) -> None:
        self.stream.write(self._text(now) + "\n")
        self.stream.flush()
        self._written = (self._fraction, self._detail)

    def close(self) -> None:
        if self.enabled and self.tty and self._drawn_at >= 0:
            self._draw(time.perf_counter())
            self.stream.write("\n")
            self.stream.flush()
        elif self.enabled and not self.tty and self._written not in (None, (self._fraction, self._detail)):
            self._write_line(time.perf_counter())  # the final state, if the last line was not it
        self.enabled = False

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def log_fraction(log: Any, t_ns: int) -> float:
    """How far `t_ns` is into `log` (its first to last message time), 0..1."""
    span = max(int(log.end_ns) - int(log.start_ns), 1)
    return (int(t_ns) - int(log.start_ns)) / span


class RunOutput:
    """A run's output folder, filled as its pipeline's windows come, inside `atomic_output`: the
    folder `tmp` with `dirs` and one CSV writer per `{file name: header}` in `csv` (`commit` moves
    it into place, `abort` or any failure while setting it up discards it: an `OSError` becomes
    the `OutputError` naming it). The base of each stage's output (`detect`, `compensate`)."""

    def __init__(self, log_path: Any, out: Any, force: bool, tables: dict[str, Any], dirs: tuple[str, ...] = ()) -> None:
        import contextlib
        import csv

        from evproc.io.atomic import atomic_output

        self.log_path, self.out = log_path, out
        self._stack = contextlib.ExitStack()
        try:
            self.tmp = self._stack.enter_context(atomic_output(out, overwrite=force, inputs=[log_path]))
            self.tmp.mkdir()
            for d in dirs:
                (self.tmp / d).mkdir()
            self._files = [self._stack.enter_context(open(self.tmp / name, "w", newline="")) for name in tables]
        except BaseException:
            self._stack.__exit__(*sys.exc_info())
            raise
        self.csv = {name: csv.writer(f) for name, f in zip(tables, self._files, strict=True)}
        for name, header in tables.items():
            self.csv[name].writerow(header)

    def commit(self, write: Callable[[], Any]) -> Any:
        """Close the tables, `write()` the rest of the folder, move it into place; → what `write`
        returned. A failure discards the folder (and is raised)."""
        try:
            for f in self._files:
                f.close()
            result = write()
        except BaseException as exc:
            self.abort(exc)
            raise
        self._stack.close()  # atomic_output commits
        return result

    def abort(self, exc: BaseException) -> None:
        """Discard the unfinished folder (after `exc`)."""
        self._stack.__exit__(type(exc), exc, exc.__traceback__)


def window_text(c: Any) -> str:
    """A compensation config's windows for a head line: `10 ms` or `5000-event`."""
    return f"{c.batch_events}-event" if c.batch_events is not None else f"{c.window_ms:g} ms"


def shared_note(summary: dict[str, Any]) -> str:
    """`, one read shared by N runs` for a run's head line when it shared its read, else empty."""
    n = summary.get("read_shared_by")
    return f", one read shared by {n} runs" if n else ""


class StageRun:
    """One run of a stage (`run_one`, `run_shared`): the log is opened with `io_config`;
    `pipeline(L)` builds its pipeline on the opened log, `output(L, pipe)` opens its output folder
    (a `RunOutput` with `add(result)`, `finish(L, pipe, elapsed_s, shared_by)` → the summary, and
    `lines(pipe, summary, reader_lines)` → (stderr lines, stdout lines)). `read_ahead`: the
    pipeline reads in a second process (`compensation.read_ahead_process`): `run_one` then starts
    it before opening the log (`reader_process.EarlyReader`)."""

    def __init__(self, io_config: IoConfig, pipeline: Callable[[Any], Any], output: Callable[[Any, Any], Any],
                 read_ahead: bool = False) -> None:
        self.io_config, self.pipeline, self.output = io_config, pipeline, output
        self.read_ahead = read_ahead


def run_one(log_path: Any, run: StageRun, label: str, t_end_ns: Callable[[Any], int],
            stdout: bool = True) -> dict[str, Any]:
    """`run` on the log, with a progress bar (`label`; `t_end_ns(result)` places a result in the
    log), its outputs moved into place, then its lines echoed (stdout's only with `stdout`);
    → its summary."""
    from evproc.io.backends import is_mcap_file
    from evproc.io.reader import open_log
    from evproc.pipeline import _reading
    from evproc.reader_process import EarlyReader, can_fork

    start = time.perf_counter()
    early = None  # an MCAP file only: opening others may leave a temporary copy (a damaged .db3) if ended
    if run.read_ahead and can_fork() and is_mcap_file(Path(log_path)):
        early = EarlyReader(log_path, run.io_config, run.pipeline)
    try:
        with open_log(log_path, run.io_config) as L:
            pipe = run.pipeline(L)
            _reading(pipe).early_reader = early
            output = run.output(L, pipe)
            try:
                with ProgressBar(label) as bar:
                    for res in pipe:
                        bar.update(log_fraction(L, t_end_ns(res)))
                        output.add(res)
            except BaseException as exc:
                output.abort(exc)
                raise
            summary = output.finish(L, pipe, time.perf_counter() - start)
            err_lines, out_lines = output.lines(pipe, summary, read_report(L))
    finally:
        if early is not None:
            early.close()  # (an error before reading: the reader is ended)
    for line in err_lines:  # after the move into place
        click.echo(line, err=True)
    if stdout:
        for line in out_lines:
            click.echo(line)
    return summary


Outcome = tuple["dict[str, Any] | Exception", list[str], list[str], float]
"""A run of `run_shared`: its summary or its exception, stderr lines, stdout lines, and its share of
the time of the read it was in (s)."""


def _abort(output: Any, exc: Exception) -> Exception:
    """Discard `output` after `exc`; → the error to report (the discarding's own, if it failed)."""
    try:
        output.abort(exc)
    except Exception as failed:  # noqa: BLE001 - the others must still be discarded
        return failed
    return exc


def run_shared(log_path: Any, runs: list[StageRun]) -> list[Outcome]:
    """Several runs of a stage on one log opened once (they must have the same `io_config`), each
    group of them whose windows are the same fed from one read (`pipeline.SharedPass`; a run that
    needs other windows or streams gets a read of its own). → per run its `Outcome`: a run that fails (its pipeline or its output) does
    not stop the others; an error opening or reading the log is every unfinished run's. A read's
    time (the first one's with the opening) is its runs' `elapsed_s`."""
    from evproc.io.reader import open_log
    from evproc.pipeline import SharedPass, _reading

    if any(run.io_config != runs[0].io_config for run in runs):
        raise ValueError("run_shared: the runs must have the same io configuration")
    results: list[Outcome | None] = [None] * len(runs)
    start = time.perf_counter()
    with open_log(log_path, runs[0].io_config) as L:
        pipes: dict[int, Any] = {}
        for k, run in enumerate(runs):
            try:
                pipes[k] = run.pipeline(L)
            except Exception as exc:  # noqa: BLE001 - this run's settings do not fit the log: this run only
                results[k] = (exc, [], [], 0.0)
        passes: dict[Any, list[int]] = {}
        for k, pipe in pipes.items():
            passes.setdefault(_reading(pipe).read_key, []).append(k)
        for members in passes.values():
            outputs: dict[int, Any] = {}
            try:
                for k in members:
                    try:
                        outputs[k] = runs[k].output(L, pipes[k])
                    except Exception as exc:  # noqa: BLE001 - this run's output folder: this run only
                        results[k] = (exc, [], [], 0.0)
                order = list(outputs)
                if not order:
                    continue
                shared = SharedPass([pipes[k] for k in order])
                for i, res in shared:
                    try:
                        outputs[order[i]].add(res)
                    except Exception as exc:  # noqa: BLE001 - writing this run's rows failed: this run only
                        shared.drop(i, exc)
            except BaseException as exc:  # the read failed (or Ctrl-C): every run of this read
                seconds = (time.perf_counter() - start) / max(len(outputs), 1)
                for k, output in outputs.items():
                    results[k] = (_abort(output, exc if isinstance(exc, Exception) else RuntimeError("interrupted")),
                                  [], [], seconds)
                if not isinstance(exc, Exception):
                    raise
                start = time.perf_counter()
                continue
            elapsed = time.perf_counter() - start
            start += elapsed
            reader_lines = read_report(L)
            for i, k in enumerate(order):
                if i in shared.errors:
                    results[k] = (_abort(outputs[k], shared.errors[i]), [], [], elapsed / len(order))
                    continue
                try:
                    summary = outputs[k].finish(L, pipes[k], elapsed, len(order))
                except Exception as exc:  # noqa: BLE001 - writing this run's outputs failed
                    results[k] = (exc, [], [], elapsed / len(order))
                    continue
                results[k] = (summary, *outputs[k].lines(pipes[k], summary, reader_lines), elapsed / len(order))
    return [r if r is not None else (RuntimeError("not run"), [], [], 0.0) for r in results]
