"""`evproc sweep GRID.yaml`: every combination of a grid as one task, on Dask (issue 10).

Each task runs the stage's own command (`evproc <stage> [LOG] <options> --out DIR/runs/<hash>`)
in-process on a worker, then the stage's metrics reader turns its outputs into one row; `detect` and
`compensate` tasks on one log run in groups that read it once (`read_groups`, `run_group`; the
outputs are those of separate runs), unless `--no-share-reads`. Simulated
logs are generated once each, by their own task, into `DIR/logs/`, and the stage tasks depend on it.

Execution: a local `dask.distributed` cluster of `--workers N` processes (one thread each) by
default, `--workers 0` runs the tasks one by one in this process, `--scheduler ADDRESS` (or a
scheduler file) uses a running cluster whose workers see the same paths. Only paths and small rows
travel through the scheduler.

Writes into DIR (default `sweeps/<grid name>/`): `results.csv` (one row per task: parameters,
metrics, runtime, status, error), `summary.md` (per swept parameter: the mean of each metric per
value), `sweep.json` (counts, timing, executor) and per task `runs/<hash>/` (the stage's outputs,
`config.yaml`, `task.json`, `stdout.txt`, `stderr.txt`, and `done.json` written last). `--resume`
skips the tasks whose `done.json` exists; `--force` reruns everything.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Self

import click

from evproc.cli.common import ProgressBar
from evproc.errors import EvprocError, InputError, OutputError, UsageError

log = logging.getLogger(__name__)
_CLI_LOCK = threading.Lock()
"""One stage run at a time per process: stdout/stderr redirection and logging are process-wide."""
_HASHER = None
LOCAL_CLUSTER_CONFIG = {
    "distributed.scheduler.allowed-failures": 1,
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}
"""Dask settings of the local cluster. `allowed-failures`: times a task may be running on a worker
that dies before it is reported failed. `MALLOC_TRIM_THRESHOLD_` unset: Dask sets it in its workers
to return memory to the OS early, which turns off glibc's adaptive mmap threshold, so every large
numpy temporary is mmap'ed and page-faulted afresh: `evproc detect` ran 1.4-1.5x slower on a worker
than in a plain process (sys time 3x)."""


# --- on the worker ---------------------------------------------------------------------------------

@contextlib.contextmanager
def _captured(out: io.StringIO, err: io.StringIO):
    """One stage run at a time: stdout into `out`, stderr and log records into `err`."""
    root = logging.getLogger()
    with _CLI_LOCK:
        saved = root.handlers[:]
        handler = logging.StreamHandler(err)
        handler.setFormatter(logging.Formatter("evproc: %(levelname)s: %(message)s"))
        root.handlers = [handler]
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                yield
        finally:
            root.handlers = saved


def _error_text(exc: BaseException) -> str:
    """A failed run's one-line error."""
    if isinstance(exc, EvprocError):
        text = str(exc)
    elif isinstance(exc, click.exceptions.Exit):
        text = f"exit code {exc.exit_code}"
    elif isinstance(exc, click.ClickException):
        text = exc.format_message()
    else:
        text = f"{type(exc).__name__}: {exc}"
    return " ".join(text.split())


def run_cli(argv: list[str]) -> tuple[str | None, str, str]:
    """Run `evproc ARGV` in this process; → (error or None, stdout, stderr). Never raises for the
    command's own failures: `EvprocError`, click usage errors and any exception become the one-line
    error. Ctrl-C (click's `Abort`) stops the sweep: `KeyboardInterrupt`."""
    from evproc.cli.main import cli

    out, err = io.StringIO(), io.StringIO()
    error: str | None = None
    try:
        with _captured(out, err):
            cli.main(args=argv, prog_name="evproc", standalone_mode=False)
    except click.exceptions.Exit as exc:
        error = None if exc.exit_code == 0 else _error_text(exc)
    except click.exceptions.Abort:
        raise KeyboardInterrupt from None
    except Exception as exc:  # noqa: BLE001 - a task's bug must not stop the sweep
        error = _error_text(exc)
    return error, out.getvalue(), err.getvalue()


def hash_log(path: str) -> dict[str, str]:
    """Worker task: the content hash of a recorded log (`{"hash": ...}` or `{"error": ...}`)."""
    global _HASHER
    from evproc.sweep import FileHasher

    if _HASHER is None:
        _HASHER = FileHasher()
    try:
        return {"hash": _HASHER(path)}
    except EvprocError as exc:
        return {"error": str(exc)}
    except Exception as exc:  # noqa: BLE001
        return {"error": f"{type(exc).__name__}: {exc}"}


def generate_log(spec: dict[str, Any]) -> dict[str, Any]:
    """Worker task: simulate one log into the cache unless its marker (`<log>.json`) says it is there.
    `spec`: path, scenario, seed, duration_s, sim_hash, config_yaml (None = default config) and
    band_workers (the simulator's band processes: 0 on a Dask worker, whose cores the cluster uses)."""
    from evproc.config import Config, from_dict
    from evproc.io.atomic import atomic_output

    path = Path(spec["path"])
    marker = path.with_name(path.name + ".json")
    if marker.exists() and path.exists():
        return {"path": str(path), "generated": False}
    t0 = time.perf_counter()
    try:
        import yaml

        from evproc.io.writer import LogWriter
        from evproc.sim.run import simulate

        cfg = from_dict(Config, yaml.safe_load(spec["config_yaml"])) if spec.get("config_yaml") else Config()
        with _CLI_LOCK, LogWriter(path, fmt="mcap", overwrite=True) as writer:
            summary = simulate(spec["scenario"], writer, spec["duration_s"], spec["seed"], cfg.sim,
                               workers=spec.get("band_workers"))
        info = {k: spec[k] for k in ("scenario", "seed", "duration_s", "sim_hash")}
        info.update(events=summary.n_events, elapsed_s=round(time.perf_counter() - t0, 3))
        with atomic_output(marker, overwrite=True) as tmp:
            tmp.write_text(json.dumps(info, indent=2) + "\n")
    except Exception as exc:  # noqa: BLE001 - EvprocError or a bug: the tasks on this log fail, the others go on
        return {"path": str(path), "error": f"simulate {spec['scenario']} seed {spec['seed']}: "
                                            f"{' '.join(str(exc).split()) or type(exc).__name__}"}
    return {"path": str(path), "generated": True}


def _prepare_run(spec: dict[str, Any]) -> tuple[list[str], Path]:
    """A task's run folder emptied (a stale, incomplete run: start afresh) and its command line
    (the configuration written beside the runs when the grid overrides it)."""
    run_dir = Path(spec["run_dir"])
    if run_dir.exists():
        shutil.rmtree(run_dir)
    argv = [spec["stage"]] + ([spec["log"]] if spec["log"] else []) + list(spec["argv"]) + ["--out", str(run_dir)]
    if spec["config_overrides"]:
        cfg_path = run_dir.parent.parent / "configs" / f"{run_dir.name}.yaml"
        cfg_path.parent.mkdir(parents=True, exist_ok=True)
        cfg_path.write_text(spec["config_yaml"])
        argv += ["--config", str(cfg_path)]
    return argv, run_dir


def _finish_run(spec: dict[str, Any], argv: list[str], error: str | None, stdout: str, stderr: str,
                runtime_s: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """A finished stage run → its row: the metrics read from its outputs, its captured output and
    `task.json` written beside them, `done.json` last when it succeeded. `extra` goes into `task.json`."""
    from evproc.io.atomic import atomic_output
    from evproc.sweep import STATUS_FAILED, STATUS_OK, read_metrics

    run_dir = Path(spec["run_dir"])
    row = dict(spec["row"])
    metrics: dict[str, Any] = {}
    if error is None:
        try:
            metrics = read_metrics(spec["stage"], run_dir)
        except EvprocError as exc:
            error = f"reading the metrics: {exc}"
        except Exception as exc:  # noqa: BLE001
            error = f"reading the metrics: {type(exc).__name__}: {exc}"
    status = STATUS_OK if error is None else STATUS_FAILED
    row = {**row, **{k: v for k, v in metrics.items() if k not in row}, "runtime_s": round(runtime_s, 3),
           "status": status, "error": error or ""}
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "stdout.txt").write_text(stdout)
        (run_dir / "stderr.txt").write_text(stderr)
        (run_dir / "task.json").write_text(json.dumps(
            {"stage": spec["stage"], "log": spec["log"], "log_hash": spec["log_hash"], "argv": argv,
             "params": spec["params"], **(extra or {})}, indent=2, default=str) + "\n")
        if not (run_dir / "config.yaml").exists():
            (run_dir / "config.yaml").write_text(spec["config_yaml"])
        if status == STATUS_OK:
            with atomic_output(run_dir / "done.json", overwrite=True) as tmp:  # last: the completion marker
                tmp.write_text(json.dumps({"row": row}, indent=2, default=str) + "\n")
    except (OSError, EvprocError) as exc:
        row.update(status=STATUS_FAILED, error=f"writing {run_dir}: {exc}")
    return row


def _failed_row(spec: dict[str, Any], error: str) -> dict[str, Any]:
    from evproc.sweep import STATUS_FAILED

    return {**spec["row"], "runtime_s": 0.0, "status": STATUS_FAILED, "error": error}


def run_task(spec: dict[str, Any], log_ready: dict[str, Any] | None = None) -> dict[str, Any]:
    """Worker task: run one stage into `spec["run_dir"]` and return its row.

    `spec`: stage, argv (options), log (path or None), config_yaml, config_overrides (bool), row (the
    parameter part), run_dir. `log_ready`: the result of the log's generation task, if any."""
    if log_ready is not None and "error" in log_ready:
        return _failed_row(spec, log_ready["error"])
    t0 = time.perf_counter()
    argv, _run_dir = _prepare_run(spec)
    error, stdout, stderr = run_cli(argv)
    return _finish_run(spec, argv, error, stdout, stderr, time.perf_counter() - t0)


SHARED_STAGES = {
    "detect": ("evproc.cli.detect", "detect", "detect_settings", "run_detect_shared"),
    "compensate": ("evproc.cli.compensate", "compensate", "compensate_settings", "run_compensate_shared"),
}
"""Stages whose tasks on one log can share a read of it: (module, command, options → settings,
settings of several runs → their outcomes)."""


def run_group(specs: list[dict[str, Any]], log_ready: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Worker task: several tasks of one stage (`SHARED_STAGES`) on one log, from one read of it
    where their windows are the same (the stage's `run_*_shared`); → their rows, in order. Each
    task's options are parsed by the stage's command itself; a task whose options or run fail is
    reported and the rest go on. The reads' log messages (a damaged log) are in the `stderr.txt` of
    every task that read the log; a task's `runtime_s` is the parsing of its options plus its
    share of its read."""
    import importlib

    if log_ready is not None and "error" in log_ready:
        return [_failed_row(spec, log_ready["error"]) for spec in specs]
    from evproc.io.atomic import check_writable

    module, command_name, settings_name, shared_name = SHARED_STAGES[specs[0]["stage"]]
    stage = importlib.import_module(module)
    command, settings_of, run_shared = (getattr(stage, n) for n in (command_name, settings_name, shared_name))
    argvs: list[list[str]] = []
    outcome: dict[int, tuple[str | None, str, str]] = {}
    seconds = [0.0] * len(specs)
    runs: list[tuple[int, Path, tuple[Any, ...]]] = []
    shared_err = io.StringIO()
    own_err = [""] * len(specs)  # what parsing each task's options printed
    with _captured(shared_err, shared_err):
        for k, spec in enumerate(specs):
            t0, mark = time.perf_counter(), shared_err.tell()
            argv, _run_dir = _prepare_run(spec)
            argvs.append(argv)
            try:
                params = dict(command.make_context(spec["stage"], argv[1:]).params)
                force = params.pop("force")
                settings = settings_of(**params)
                check_writable(Path(params["out"]), force, [params["log"]])
            except (EvprocError, click.ClickException) as exc:
                outcome[k] = (_error_text(exc), "", "")
                continue
            finally:
                seconds[k] = time.perf_counter() - t0
                own_err[k] = shared_err.getvalue()[mark:]
            runs.append((k, params["log"], settings))
        reading = shared_err.tell()
        # runs on the same log with the same io configuration share the opened log
        groups: list[list[tuple[int, Path, tuple[Any, ...]]]] = []
        for run in runs:
            for g in groups:
                if g[0][1] == run[1] and g[0][2][0].io == run[2][0].io:
                    g.append(run)
                    break
            else:
                groups.append([run])
        for g in groups:
            t0 = time.perf_counter()
            try:
                results = run_shared(g[0][1], [r[2] for r in g])
            except Exception as exc:  # noqa: BLE001 - opening the log failed: all of them
                share = (time.perf_counter() - t0) / len(g)
                results = [(exc, [], [], share) for _ in g]
            for (k, _log, _settings), (result, err_lines, out_lines, run_s) in zip(g, results, strict=True):
                error = _error_text(result) if isinstance(result, BaseException) else None
                outcome[k] = (error, "".join(f"{ln}\n" for ln in out_lines), "".join(f"{ln}\n" for ln in err_lines))
                seconds[k] += run_s
    common = shared_err.getvalue()[reading:]  # the reads' messages: every task that read the log
    ran = {k for k, _, _ in runs}
    names = [Path(spec["run_dir"]).name for spec in specs]
    return [_finish_run(spec, argvs[k], outcome[k][0], outcome[k][1],
                        own_err[k] + (common if k in ran else "") + outcome[k][2], seconds[k],
                        {"group": [n for n in names if n != names[k]]})
            for k, spec in enumerate(specs)]


# --- executors -------------------------------------------------------------------------------------

def _environ(name: str) -> str | None:
    """Run on each worker: its environment variable `name`."""
    return os.environ.get(name)


class _Lazy:
    """A serial 'future': runs on first `.result()`, resolving `_Lazy` arguments first."""

    def __init__(self, fn: Any, args: tuple[Any, ...]) -> None:
        self.fn, self.args, self.done, self.value = fn, args, False, None

    def result(self) -> Any:
        if not self.done:
            self.value = self.fn(*[a.result() if isinstance(a, _Lazy) else a for a in self.args])
            self.done = True
        return self.value


class SerialRunner:
    """`--workers 0`: the tasks one by one in this process, in submission order."""

    description = "serial (this process)"
    sim_band_workers = None  # the simulator's default band processes
    slots = 1
    """Tasks that run at once."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def submit(self, fn: Any, *args: Any, key: str) -> _Lazy:
        return _Lazy(fn, args)

    def gather(self, futures: list[_Lazy]) -> list[Any]:
        return [f.result() for f in futures]

    def as_completed(self, futures: list[_Lazy]):
        for f in futures:
            try:
                yield f, f.result(), None
            except Exception as exc:  # noqa: BLE001
                yield f, None, exc


@contextlib.contextmanager
def _ctrl_c_ignored():
    """SIGINT ignored while the local cluster starts (about a second). The worker processes spawned
    meanwhile inherit the ignoring through exec (a handler or a blocked mask would not survive
    their start); a Ctrl-C in that second is lost, later ones stop the sweep. Outside the main
    thread: no change."""
    import signal

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is None:
        yield  # None: a handler set outside Python, which could not be restored
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def dask_setup(worker: Any) -> None:
    """Dask preload of the local cluster's workers (`preload=["evproc.cli.sweep"]`): ignore Ctrl-C.
    The terminal sends SIGINT to the whole process group; this process stops the cluster, and the
    workers would otherwise each print their KeyboardInterrupt traceback."""
    import signal

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _check_scheduler_file(path: Path) -> None:
    """A Dask scheduler file is JSON with the scheduler's `address`; else `InputError`."""
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"not a Dask scheduler file (JSON expected): {' '.join(str(exc).split())}", path) from None
    if not isinstance(info, dict) or not isinstance(info.get("address"), str):
        raise InputError("not a Dask scheduler file: no \"address\"", path)


class DaskRunner:
    """A local `dask.distributed` cluster (`workers` processes, one thread each, loopback) or a
    client of the scheduler at `scheduler` (address or scheduler file)."""

    def __init__(self, workers: int, scheduler: str | None) -> None:
        self.workers, self.scheduler = workers, scheduler
        self.sim_band_workers = 0  # one core per simulation: the cluster runs several at once
        self.slots = workers
        """Tasks that run at once: the local workers, or the threads of the scheduler's workers."""
        self.cluster = self.client = None
        self.description = ""

    def __enter__(self) -> Self:
        import dask
        from distributed import Client, LocalCluster

        verbose = logging.getLogger().getEffectiveLevel() <= logging.DEBUG
        if not verbose:  # Dask's INFO chatter only with -vv
            for name in ["distributed", *logging.root.manager.loggerDict]:
                if name.startswith("distributed"):
                    logging.getLogger(name).setLevel(logging.WARNING)
        try:
            if self.scheduler is None:
                # no dashboard; the scheduler's HTTP endpoint on a free loopback port, not on :8787
                # a task whose worker dies is retried once (it may have died with a neighbour), then
                # reported as failed (KilledWorker) instead of killing worker after worker;
                # the workers' own log only with -vv: their errors are the tasks' (in the rows) or
                # the heartbeats that race the cluster's shutdown (a traceback, harmless)
                with dask.config.set(LOCAL_CLUSTER_CONFIG), _ctrl_c_ignored():
                    self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                host="127.0.0.1", dashboard_address=None,
                                                silence_logs=logging.INFO if verbose else logging.CRITICAL,
                                                scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                                preload=[*(dask.config.get("distributed.worker.preload", None)
                                                           or []), __name__])  # the user's own too
                self.client = Client(self.cluster)
                self.description = f"local cluster, {self.workers} worker processes"
            else:
                if Path(self.scheduler).is_file():
                    _check_scheduler_file(Path(self.scheduler))
                    self.client = Client(scheduler_file=self.scheduler, timeout="30s")
                else:
                    self.client = Client(self.scheduler, timeout="30s")
                self.client.wait_for_workers(1, timeout=60)
                workers = self.client.scheduler_info().get("workers", {})
                if any(v is not None for v in self.client.run(_environ, "MALLOC_TRIM_THRESHOLD_").values()):
                    log.warning("the cluster's workers run with MALLOC_TRIM_THRESHOLD_ set (Dask's default), "
                                "which makes evproc's numpy work up to 1.5x slower; unset it in the workers' "
                                "Dask configuration (see the README, sweeps)")
                self.slots = max(1, sum(int(w.get("nthreads", 1)) for w in workers.values()))
                self.description = f"scheduler {self.client.scheduler.address}, {len(workers)} workers"
        except (OSError, TimeoutError, ValueError, KeyError, TypeError) as exc:  # a bad address or scheduler file
            self.__exit__()
            where = self.scheduler or "local cluster"
            text = " ".join(str(exc).split()) or type(exc).__name__
            raise InputError(f"cannot start or reach the Dask cluster: {text}", where) from None
        except BaseException:  # Ctrl-C while connecting
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def submit(self, fn: Any, *args: Any, key: str) -> Any:
        return self.client.submit(fn, *args, key=key, pure=False, retries=0)

    def gather(self, futures: list[Any]) -> list[Any]:
        return self.client.gather(futures)

    def as_completed(self, futures: list[Any]):
        from distributed import as_completed

        for f in as_completed(futures):
            try:
                yield f, f.result(), None
            except Exception as exc:  # noqa: BLE001 - KilledWorker (worker died), failed dependency, lost link
                yield f, None, exc


# --- progress --------------------------------------------------------------------------------------

class Progress:
    """One bar over tasks (`ProgressBar`; a line per 5 % when stderr is not a terminal), failures
    and cached tasks counted in its label."""

    def __init__(self, total: int, stream: Any = None) -> None:
        self.total, self.done, self.failed, self.cached = total, 0, 0, 0
        self.bar = ProgressBar("sweep", stream, lines_off_terminal=True)

    def update(self, status: str) -> None:
        self.done += 1
        self.failed += status == "failed"
        self.cached += status == "cached"
        self.bar.update(self.done / max(self.total, 1),
                        f"{self.done}/{self.total} tasks, {self.failed} failed, {self.cached} cached")
        if self.done == self.total:
            self.bar.close()


# --- the command -----------------------------------------------------------------------------------

def _stage_options(stage: str) -> dict[str, click.Option]:
    """The stage command's options by name without dashes; `UsageError` when the stage is not installed."""
    import importlib

    from evproc.cli.main import COMMANDS

    entry = COMMANDS.get(stage)
    if entry is None or importlib.util.find_spec(entry[0]) is None:
        raise UsageError(f"stage {stage!r} is not available in this evproc")
    command = getattr(importlib.import_module(entry[0]), entry[1])
    names: dict[str, click.Option] = {}
    for p in command.params:
        if isinstance(p, click.Option):
            for opt in (*p.opts, *p.secondary_opts):
                names[opt.lstrip("-")] = p
    return names


def check_options(grid: Any, where: Path) -> None:
    """Every grid option must be an option of the stage (flags take true/false, choices and numbers
    valid); simulator scenarios must exist."""
    from evproc.sim.scenarios import SCENARIOS

    bad = sorted({s.scenario for s in grid.logs if s.simulated and s.scenario not in SCENARIOS})
    if bad:
        raise InputError(f"grid: simulate: unknown scenario(s) {', '.join(bad)} (choose from {', '.join(SCENARIOS)})",
                         where)
    known = _stage_options(grid.stage)
    for name, values in grid.options.items():
        opt = known.get(name)
        if opt is None:
            raise InputError(f"grid: options: {grid.stage} has no option --{name}", where)
        if opt.is_flag:
            if any(not isinstance(v, bool) for v in values):
                raise InputError(f"grid: options: --{name} is a flag, give true or false", where)
            continue
        if isinstance(opt.type, click.Path):
            continue  # paths are the workers' business
        for v in values:
            if v is None or v is False:
                continue
            try:  # choices and numbers checked before anything runs
                opt.type.convert(",".join(map(str, v)) if isinstance(v, list) else str(v), opt, None)
            except click.BadParameter as exc:
                raise InputError(f"grid: options: {exc.format_message()}", where) from None


def load_grid(path: Path, cache_dir: Path) -> Any:
    from evproc.config import read_yaml
    from evproc.sweep import parse_grid

    data = read_yaml(path, "grid")
    grid = parse_grid(data, path.resolve().parent, cache_dir, path)
    check_options(grid, path)
    return grid


def _read_done(run_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((run_dir / "done.json").read_text())["row"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


READ_PARAMS = ("window-ms", "batch-events", "depth-cue", "static-only", "methods", "gamma", "events-topic",
               "imu-topic", "depth-topic", "camera-info-topic", "odometry-topic", "polarity-inverted", "camera",
               "compensation.window_ms", "compensation.batch_events", "compensation.depth_max_dt_ms",
               "compensation.imu_mean_samples", "compensation.imu_max_gap_ms", "compensation.odometry_max_gap_ms",
               "compensation.lookahead_ms", "compensation.static_only", "compensation.methods", "compensation.gamma",
               "compensation.read_ahead_process", "detection.depth_cue.enabled")
"""Grid parameters (options and `config:` keys, besides every `io.*` key) that may change which
windows or streams a task reads: tasks that differ in them are not grouped (they could not share)."""


def _read_signature(params: dict[str, Any]) -> tuple[str, ...]:
    return tuple(f"{k}={params[k]!r}" for k in sorted(params) if k in READ_PARAMS or k.startswith("io."))


GROUP_MAX_TASKS = 16
"""At most this many tasks share one read: each adds its own pipeline's memory (about 3 MB at
240×180) to the worker's."""


def read_groups(stage: str, pending: list[tuple[int, dict[str, Any]]], slots: int
                ) -> list[list[tuple[int, dict[str, Any]]]]:
    """The pending tasks in units of work: tasks of a `SHARED_STAGES` stage on the same log and alike
    in `READ_PARAMS` in groups that read it once (`run_group`), at most ceil(tasks / `slots`) (and
    `GROUP_MAX_TASKS`) per group so that every worker slot gets work; every other task alone.
    `slots` 0: every task alone."""
    if stage not in SHARED_STAGES or slots <= 0:
        return [[t] for t in pending]
    size = max(1, min(math.ceil(len(pending) / slots), GROUP_MAX_TASKS))
    by_read: dict[tuple[Any, ...], list[tuple[int, dict[str, Any]]]] = {}
    for t in pending:  # tasks that would read alike, together (the worker checks it exactly)
        by_read.setdefault((t[1]["log"], *_read_signature(t[1]["params"])), []).append(t)
    units = []
    for tasks in by_read.values():
        n = math.ceil(len(tasks) / size)  # groups of this log, sizes differing by at most one
        units += [tasks[k::n] for k in range(n)]
    return sorted(units, key=lambda u: u[0][0])


def run_sweep(grid: Any, out: Path, runner: Any, resume: bool, title: str,
              progress_stream: Any = None, share_reads: bool = True) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run every task of `grid` on `runner`, write `results.csv`, `summary.md` and `sweep.json` into
    `out`; → (rows in grid order, sweep info). `share_reads`: `detect` and `compensate` tasks on one
    log share a read of it (`read_groups`); else every task reads its log itself."""
    from evproc.config import dump_yaml
    from evproc.io.atomic import remove_stale_temporaries
    from evproc.sweep import (
        STATUS_CACHED,
        STATUS_FAILED,
        apply_overrides,
        expand,
        task_hash,
        task_row,
    )

    t0 = time.perf_counter()
    token = uuid.uuid4().hex[:8]  # Dask keys unique to this sweep on a shared cluster
    tasks = expand(grid)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    if remove_stale_temporaries(out / "runs"):  # an earlier sweep here was killed mid-task
        logging.getLogger(__name__).info("removed the temporaries of interrupted tasks in %s", out / "runs")
    recorded = list(dict.fromkeys(t.log.path for t in tasks if t.log is not None and not t.log.simulated))
    hashes = dict(zip(recorded, runner.gather([runner.submit(hash_log, p, key=f"hash-{k}-{token}")
                                               for k, p in enumerate(recorded)])))
    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    pending: list[tuple[int, dict[str, Any]]] = []
    first_of: dict[str, int] = {}
    copies: list[tuple[int, int]] = []  # (task, earlier task with the same hash: same content, run once)
    bar = Progress(len(tasks), progress_stream)
    for i, task in enumerate(tasks):
        log = task.log
        log_hash = None if log is None else log.sim_hash if log.simulated else hashes[log.path].get("hash")
        digest = task_hash(task, log_hash if log_hash is not None or log is None else f"unreadable:{log.path}")
        run_dir = out / "runs" / digest
        base = task_row(task, digest, str(Path("runs") / digest))
        if digest in first_of:
            copies.append((i, first_of[digest]))
            continue
        first_of[digest] = i
        if log is not None and log_hash is None:
            rows[i] = {**base, "runtime_s": 0.0, "status": STATUS_FAILED, "error": hashes[log.path]["error"]}
        elif resume and (done := _read_done(run_dir)) is not None:
            rows[i] = {**done, "log": base["log"], "status": STATUS_CACHED}
        else:
            pending.append((i, {"stage": task.stage, "argv": task.argv(), "log": log.path if log else None,
                                "log_hash": log_hash, "config_yaml": task.config_yaml,
                                "config_overrides": bool(task.config_overrides), "params": task.params(),
                                "row": base, "run_dir": str(run_dir.resolve())}))
            continue
        bar.update(rows[i]["status"])
    # one generation task per simulated log that a pending task needs
    gen: dict[str, Any] = {}
    for i, _ in pending:
        log = tasks[i].log
        if log is not None and log.simulated and log.path not in gen:
            sim_over = {k: v for k, v in tasks[i].config_overrides.items() if k.startswith("sim.")}
            Path(log.path).parent.mkdir(parents=True, exist_ok=True)
            spec = {"path": log.path, "scenario": log.scenario, "seed": log.seed, "duration_s": log.duration_s,
                    "sim_hash": log.sim_hash,
                    "config_yaml": dump_yaml(apply_overrides(sim_over)) if sim_over else None,
                    "band_workers": runner.sim_band_workers}
            gen[log.path] = runner.submit(generate_log, spec, key=f"simulate-{log.sim_hash[:16]}-{token}")
    futures = {}
    units = read_groups(grid.stage, pending, runner.slots if share_reads else 0)
    for unit in units:
        i, spec = unit[0]
        log = tasks[i].log
        dep = gen.get(log.path) if log is not None else None
        if len(unit) == 1:
            fut = runner.submit(run_task, spec, dep, key=f"{tasks[i].stage}-{Path(spec['run_dir']).name}-{token}")
        else:
            fut = runner.submit(run_group, [s for _, s in unit], dep,
                                key=f"{tasks[i].stage}-group-{Path(spec['run_dir']).name}-{token}")
        futures[fut] = unit
    for fut, result, exc in runner.as_completed(list(futures)):
        unit = futures[fut]
        results = result if len(unit) > 1 and exc is None else [result]
        for (i, spec), res in zip(unit, results if exc is None else [None] * len(unit), strict=True):
            if exc is not None:
                res = _failed_row(spec, _error_text(exc))
            rows[i] = res
            bar.update(res["status"])
    for i, j in copies:
        rows[i] = {**rows[j], "log": tasks[i].log.path if tasks[i].log else ""}
        bar.update(rows[i]["status"])
    final = [r for r in rows if r is not None]
    info = {"grid": title, "stage": grid.stage, "tasks": len(tasks),
            "run": len(pending), "cached": sum(r["status"] == STATUS_CACHED for r in final),
            "failed": sum(r["status"] == STATUS_FAILED for r in final),
            "logs_generated": sum(1 for f in gen.values() if (_safe_result(f) or {}).get("generated")),
            "elapsed_s": round(time.perf_counter() - t0, 3), "executor": runner.description,
            "shared_reads": _sharing(out, [rows[i] for u in units if len(u) > 1 for i, _ in u],
                                     sum(len(u) > 1 for u in units))}
    write_results(out, final, grid, title, info)
    return final, info


def _sharing(out: Path, grouped: list[dict[str, Any] | None], groups: int) -> dict[str, int]:
    """What the groups shared, from their tasks' `summary.json` (`read_shared_by`): groups, tasks
    in groups, tasks that shared a read with others, and the reads those made."""
    shared_by = []
    for r in grouped:
        try:
            n = json.loads((out / r["out"] / "summary.json").read_text()).get("read_shared_by", 1)
        except (TypeError, KeyError, OSError, ValueError):  # failed: no summary
            continue
        if isinstance(n, int) and n > 1:
            shared_by.append(n)
    return {"groups": groups, "tasks_in_groups": len(grouped), "tasks_sharing_a_read": len(shared_by),
            "reads_shared": round(sum(1 / n for n in shared_by))}


def _safe_result(future: Any) -> Any:
    try:
        return future.result()
    except Exception:  # noqa: BLE001
        return None


def write_results(out: Path, rows: list[dict[str, Any]], grid: Any, title: str, info: dict[str, Any]) -> None:
    import csv

    from evproc.io.atomic import atomic_output
    from evproc.sweep import (
        columns,
        default_summary_metrics,
        format_cell,
        metric_names,
        summary_markdown,
        swept_columns,
    )

    params = list(grid.options) + list(grid.config)
    cols = columns(rows, params)
    with atomic_output(out / "results.csv", overwrite=True) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([format_cell(r.get(c, "")) for c in cols])
    swept = swept_columns(rows, params)
    metrics = grid.summary_metrics or default_summary_metrics(grid.stage, metric_names(rows, params))
    with atomic_output(out / "summary.md", overwrite=True) as tmp:
        tmp.write_text(summary_markdown(rows, swept, metrics, f"Sweep {title}: {grid.stage}"))
    with atomic_output(out / "sweep.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(info, indent=2) + "\n")


@click.command("sweep")
@click.argument("grid_path", metavar="GRID", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Output folder (default sweeps/<grid name>).")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="Worker processes of the local Dask cluster (default: the number of cores); "
                   "0 runs the tasks one by one in this process.")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Use a running Dask scheduler: tcp://host:8786 or its scheduler file (JSON).")
@click.option("--log-cache", type=click.Path(path_type=Path), default=None,
              help="Folder of the simulated logs (default DIR/logs); share it between sweeps to generate each once.")
@click.option("--resume", is_flag=True, help="Skip the tasks whose outputs are complete (runs/<hash>/done.json).")
@click.option("--force", is_flag=True, help="Rerun every task of an existing output folder.")
@click.option("--share-reads/--no-share-reads", default=True, show_default=True,
              help="detect and compensate tasks on the same log read it once per group of tasks on a worker; "
                   "with --no-share-reads every task reads its log (runtime_s per task as a plain run).")
def sweep(grid_path: Path, out: Path | None, workers: int | None, scheduler: str | None, log_cache: Path | None,
          resume: bool, force: bool, share_reads: bool) -> None:
    """Run every combination of GRID (logs × parameters) as one task, on a Dask cluster."""
    if resume and force:
        raise UsageError("give --resume or --force, not both")
    if scheduler is not None and workers is not None:
        raise UsageError("--workers starts a local cluster; with --scheduler the cluster's workers are used")
    out = (out if out is not None else Path("sweeps") / grid_path.stem).resolve()
    if (out / "results.csv").exists() and not (resume or force):
        raise OutputError("holds a sweep already (use --resume to continue it or --force to rerun it)", out)
    grid = load_grid(grid_path, log_cache.resolve() if log_cache is not None else out / "logs")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the output folder: {exc.strerror}", out) from None
    n = workers if workers is not None else (os.cpu_count() or 1)
    runner = SerialRunner() if scheduler is None and n == 0 else DaskRunner(n, scheduler)
    with runner:
        rows, info = run_sweep(grid, out, runner, resume, grid_path.name, share_reads=share_reads)
    click.echo(f"{out}: {info['tasks']} tasks ({info['run']} run, {info['cached']} cached, {info['failed']} failed) "
               f"in {info['elapsed_s']:.1f} s on {info['executor']}; wrote results.csv, summary.md, runs/")
    if info["failed"]:
        first = next(r for r in rows if r["status"] == "failed")
        raise EvprocError(f"{info['failed']} of {info['tasks']} tasks failed, the first: {first['error']} "
                          f"(all in summary.md)", out / "results.csv")
