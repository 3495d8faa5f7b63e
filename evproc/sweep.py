"""Grids of stage runs (`evproc sweep`, issue 10): grid → tasks, content hashes, result rows, summaries.

A grid (YAML) names the stage, the logs (paths or globs, relative to the grid file) and/or
simulator scenarios with seeds, the stage's command-line options and configuration overrides;
every combination of a log and one value of each listed parameter is one task:

    stage: detect                  # compensate | detect | plan | report
    logs: [flights/*.mcap]         # optional
    simulate:                      # optional: logs generated once per (scenario, seed, duration)
      scenarios: [ball, static]
      seeds: [100]
      duration_s: 4.0
    options:                       # the stage's options; a list is swept, a scalar is fixed
      method: [linear, nonlinear]
      threshold: [adaptive, fixed]
      window-ms: 10                # true = flag given, false/null = not given
    config:                        # dotted configuration keys; a list is swept
      detection.threshold.k_sigma: [1.0, 1.5]
      compensation.methods: [[none, linear]]   # a list-valued field: wrap it in a list
    summary: [recall, precision]   # optional: metric columns of the summary tables

A task's hash is sha256(stage, log content hash, the stage options, the resolved configuration
YAML, evproc version); its outputs live in `runs/<hash>/`. The content hash of a recorded log is the
sha256 of its bytes (streamed, cached by path, size and mtime); of a simulated log, of the
parameters that generate it.
"""

from __future__ import annotations

import csv
import glob
import hashlib
import itertools
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evproc import __version__
from evproc.config import Config, dump_yaml, from_dict, to_dict
from evproc.errors import InputError

STAGES = ("compensate", "detect", "plan", "report")
NEEDS_LOG = {"compensate": True, "detect": True, "plan": False, "report": True}
"""Stages that must be given a log (plan runs its closed-loop scenarios without one)."""
MANAGED_OPTIONS = ("out", "force", "config")
"""Options the sweep sets itself: each task's `--out`, never `--force`, `--config` from `config:`."""
GRID_KEYS = ("stage", "logs", "simulate", "options", "config", "summary")
ROW_FRONT = ("task", "stage", "log", "sim_scenario", "sim_seed", "sim_duration_s")
ROW_BACK = ("runtime_s", "status", "error", "out")
STATUS_OK, STATUS_CACHED, STATUS_FAILED = "ok", "cached", "failed"
_GLOB_CHARS = set("*?[")


@dataclass(frozen=True)
class LogSource:
    """A task's input log: a recorded file (`path`) or a simulator run (`scenario`, `seed`, `duration_s`)."""

    path: str
    """Absolute path of the log (for a simulated log: where the sweep generates it)."""
    scenario: str | None = None
    seed: int | None = None
    duration_s: float | None = None
    sim_hash: str | None = None
    """Simulated logs: content hash from the generating parameters (scenario, seed, duration,
    `sim` configuration, evproc version)."""

    @property
    def simulated(self) -> bool:
        return self.scenario is not None


@dataclass
class Grid:
    """A parsed grid: what to run, before expansion into tasks."""

    stage: str
    logs: list[LogSource]
    options: dict[str, list[Any]]
    """Option name (without dashes) → values (one value = fixed)."""
    config: dict[str, list[Any]]
    """Dotted configuration key → values."""
    summary_metrics: list[str] | None = None


@dataclass
class Task:
    """One combination: a stage run on one log (or none) with one value of every parameter."""

    stage: str
    log: LogSource | None
    options: dict[str, Any]
    config_overrides: dict[str, Any]
    config_yaml: str
    """The resolved configuration (defaults + overrides) as YAML: what the hash covers."""

    def params(self) -> dict[str, Any]:
        """Parameter columns of the task's row."""
        return {**self.options, **self.config_overrides}

    def argv(self) -> list[str]:
        """The stage's options on the command line (without LOG, `--out` and `--config`)."""
        return options_argv(self.options)


def _as_list(value: Any) -> list[Any]:
    return list(value) if isinstance(value, list) else [value]


def _fail(message: str, where: Path | str | None) -> InputError:
    return InputError(f"grid: {message}", where)


def apply_overrides(overrides: dict[str, Any], base: Config | None = None) -> Config:
    """`Config` with dotted-key overrides applied (`detection.threshold.k_sigma: 1.0`); checks names and types."""
    data = to_dict(base if base is not None else Config())
    for key, value in overrides.items():
        node = data
        parts = key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, dict) or part not in node:
                raise InputError(f"grid: config: unknown key {'.'.join(parts[:i + 1])!r}")
            if i == len(parts) - 1:
                if isinstance(node[part], dict):
                    raise InputError(f"grid: config: {key!r} is a section, give one of its fields")
                node[part] = value
            else:
                node = node[part]
    return from_dict(Config, data, "grid: config")


def parse_grid(data: Any, base_dir: Path, cache_dir: Path, where: str | Path | None = None) -> Grid:
    """Grid mapping (from YAML) → `Grid`. Relative log paths are relative to `base_dir`; simulated logs
    go to `cache_dir`. A glob matching nothing is an error; a missing literal path is not (its tasks fail)."""
    if not isinstance(data, dict):
        raise _fail("expected a mapping with `stage`, `logs`/`simulate`, `options`, `config`", where)
    unknown = sorted(set(data) - set(GRID_KEYS))
    if unknown:
        raise _fail(f"unknown key(s) {', '.join(unknown)} (known: {', '.join(GRID_KEYS)})", where)
    stage = data.get("stage")
    if stage not in STAGES:
        raise _fail(f"`stage` must be one of {', '.join(STAGES)}, got {stage!r}", where)
    options = _parse_params(data.get("options") or {}, "options", where)
    options = {name.lstrip("-").replace("_", "-"): values for name, values in options.items()}
    for name in options:
        if name in MANAGED_OPTIONS:
            raise _fail(f"options: `{name}` is set by the sweep (use the `config:` section for configuration)",
                        where)
    config = _parse_params(data.get("config") or {}, "config", where)
    for values in itertools.product(*config.values()):  # fail on a bad key or value before anything runs
        apply_overrides(dict(zip(config, values)))
    sim_over = {k: v for k, v in config.items() if k.startswith("sim.")}
    logs = [LogSource(p) for p in _expand_logs(data.get("logs"), base_dir, where)]
    sim = data.get("simulate")
    if sim is not None:
        logs += _sim_sources(sim, sim_over, cache_dir, where)
    elif sim_over:
        raise _fail("config: `sim.*` keys need a `simulate:` section", where)
    if NEEDS_LOG[stage] and not logs:
        raise _fail(f"stage {stage} needs logs: give `logs:` or `simulate:`", where)
    summary = data.get("summary")
    if summary is not None and not (isinstance(summary, list) and all(isinstance(s, str) for s in summary)):
        raise _fail("`summary` must be a list of metric names", where)
    return Grid(stage, logs, options, config, summary)


def _parse_params(section: Any, name: str, where: str | Path | None) -> dict[str, list[Any]]:
    if not isinstance(section, dict):
        raise _fail(f"`{name}` must be a mapping of name → value or list of values", where)
    out: dict[str, list[Any]] = {}
    for key, value in section.items():
        values = list({repr(v): v for v in _as_list(value)}.values())  # a value listed twice runs once
        if not values:
            raise _fail(f"{name}: {key}: empty list of values", where)
        out[str(key)] = values
    return out


def _expand_logs(logs: Any, base_dir: Path, where: str | Path | None) -> list[str]:
    if logs is None:
        return []
    paths: list[str] = []
    for item in _as_list(logs):
        if not isinstance(item, str) or not item:
            raise _fail(f"logs: expected paths or globs, got {item!r}", where)
        pattern = os.path.expanduser(item)
        pattern = pattern if os.path.isabs(pattern) else str(base_dir / pattern)
        if _GLOB_CHARS & set(item):
            found = sorted(glob.glob(pattern, recursive=True))
            if not found:
                raise _fail(f"logs: {item!r} matches no file", where)
            paths += [os.path.abspath(p) for p in found]
        else:
            paths.append(os.path.abspath(pattern))
    return list(dict.fromkeys(paths))


def _sim_sources(sim: Any, sim_over: dict[str, list[Any]], cache_dir: Path,
                 where: str | Path | None) -> list[LogSource]:
    if not isinstance(sim, dict) or not sim.get("scenarios"):
        raise _fail("`simulate` needs `scenarios` (and optionally `seeds`, `duration_s`)", where)
    bad = sorted(set(sim) - {"scenarios", "seeds", "duration_s"})
    if bad:
        raise _fail(f"simulate: unknown key(s) {', '.join(bad)}", where)
    scenarios = [str(s) for s in _as_list(sim["scenarios"])]
    seeds = _as_list(sim.get("seeds", [0]))
    durations = _as_list(sim.get("duration_s", [None]))
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise _fail(f"simulate: seeds must be integers, got {seeds}", where)
    for d in durations:
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, float)) or not d > 0):
            raise _fail(f"simulate: duration_s must be > 0 (s), got {d!r}", where)
    sources = []
    for sim_values in itertools.product(*sim_over.values()) if sim_over else [()]:
        sim_yaml = dump_yaml(apply_overrides(dict(zip(sim_over, sim_values))).sim)
        for scenario, seed, duration in itertools.product(scenarios, seeds, durations):
            dur = None if duration is None else float(duration)
            digest = sim_log_hash(scenario, seed, dur, sim_yaml)
            name = f"{scenario}_s{seed}_{'default' if dur is None else format(dur, 'g')}s_{digest[:8]}.mcap"
            sources.append(LogSource(str(cache_dir.resolve() / name), scenario, seed, dur, digest))
    return list(dict.fromkeys(sources))


def sim_log_hash(scenario: str, seed: int, duration_s: float | None, sim_yaml: str) -> str:
    """Content hash of a simulated log from what generates it (the simulator is deterministic per seed)."""
    return _sha256_json({"scenario": scenario, "seed": seed, "duration_s": duration_s, "sim": sim_yaml,
                         "version": __version__})


def expand(grid: Grid) -> list[Task]:
    """Every combination of log × option values × config values, in grid order (logs outermost)."""
    tasks = []
    opt_names, cfg_names = list(grid.options), list(grid.config)
    logs: list[LogSource | None] = list(grid.logs) or [None]
    for log in logs:
        for opt_values in itertools.product(*grid.options.values()):
            for cfg_values in itertools.product(*grid.config.values()):
                over = dict(zip(cfg_names, cfg_values))
                if log is not None and log.simulated and any(k.startswith("sim.") for k in over):
                    # a simulated log belongs to the tasks whose sim overrides generated it
                    sim_yaml = dump_yaml(apply_overrides({k: v for k, v in over.items() if k.startswith("sim.")}).sim)
                    if log.sim_hash != sim_log_hash(log.scenario or "", log.seed or 0, log.duration_s, sim_yaml):
                        continue
                cfg = apply_overrides(over)
                tasks.append(Task(grid.stage, log, dict(zip(opt_names, opt_values)), over, dump_yaml(cfg)))
    return tasks


def options_argv(options: dict[str, Any]) -> list[str]:
    """`{"method": "linear", "no-figures": True, "seeds": 2}` → `--method linear --no-figures --seeds 2`.
    `True` gives the flag, `False`/`None` omit the option, a list becomes comma-separated."""
    argv: list[str] = []
    for name, value in options.items():
        flag = f"--{name}"
        if value is True:
            argv.append(flag)
        elif value is False or value is None:
            continue
        elif isinstance(value, list):
            argv += [flag, ",".join(_scalar_text(v) for v in value)]
        else:
            argv += [flag, _scalar_text(value)]
    return argv


def _scalar_text(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _sha256_json(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def task_hash(task: Task, log_hash: str | None) -> str:
    """sha256 of (stage, log content hash, stage options, resolved config YAML, evproc version); 16 hex digits."""
    return _sha256_json({"stage": task.stage, "log": log_hash, "argv": task.argv(), "config": task.config_yaml,
                         "version": __version__})[:16]


class FileHasher:
    """sha256 of a log's bytes (a file, or every file of a folder such as a ROS 2 bag), streamed;
    cached by (path, size, mtime) so a log shared by many tasks is read once."""

    def __init__(self, chunk_bytes: int = 1 << 20) -> None:
        self.chunk_bytes = chunk_bytes
        self._cache: dict[tuple[str, int, int], str] = {}

    def __call__(self, path: str | Path) -> str:
        p = Path(path)
        if not p.exists():
            raise InputError("no such file", p)
        try:
            files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
            stats = [(str(f), f.stat()) for f in files]
        except OSError as exc:
            raise InputError(f"cannot read the log: {exc.strerror or exc}", p) from None
        key = (str(p.resolve()), sum(s.st_size for _, s in stats), max((s.st_mtime_ns for _, s in stats), default=0))
        if key in self._cache:
            return self._cache[key]
        h = hashlib.sha256()
        for f, _ in stats:
            if p.is_dir():
                h.update(os.path.relpath(f, p).encode() + b"\0")
            try:
                with open(f, "rb") as fh:
                    while block := fh.read(self.chunk_bytes):
                        h.update(block)
            except OSError as exc:
                raise InputError(f"cannot read the log: {exc.strerror or exc}", f) from None
        self._cache[key] = h.hexdigest()
        return self._cache[key]


# --- metrics readers: a stage's output folder → flat {name: scalar} -------------------------------

def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Nested mapping → {"a.b": scalar}; lists and strings are dropped, booleans become 0/1."""
    out: dict[str, Any] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(obj, bool):
        out[prefix[:-1]] = int(obj)
    elif isinstance(obj, (int, float)) or obj is None:
        out[prefix[:-1]] = obj
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("the stage wrote no such file", path) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"not readable JSON: {exc}", path) from None


def _read_csv(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        raise InputError("the stage wrote no such file", path) from None


def _number(text: str) -> float | int | str:
    if text in ("True", "False"):
        return int(text == "True")
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def metrics_json(out: Path) -> dict[str, Any]:
    """Default reader: the flattened `metrics.json` (detect, report); none when the stage wrote none
    (detect on a log without ground truth)."""
    path = out / "metrics.json"
    return flatten(_read_json(path)) if path.exists() else {}


def metrics_compensate(out: Path) -> dict[str, Any]:
    """compensate: the `all` row of `density_table.csv` (mean density per method, gains over linear in %)."""
    rows = _read_csv(out / "density_table.csv")
    row = next((r for r in rows if r.get("segment") == "all"), None)
    if row is None:
        return {"windows": 0}
    return {(k if k == "windows" or k.startswith("gain_") else f"density_{k}"): _number(v)
            for k, v in row.items() if k != "segment"}


def _mean(values: list[Any]) -> float:
    finite = [v for v in map(_to_float, values) if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def metrics_plan(out: Path) -> dict[str, Any]:
    """plan (closed loop): per planner over the runs of `metrics.csv`: runs, success rate, collision
    rate, mean and minimum clearance (m), mean path length (m) and time to goal (s). Prefixed
    `<planner>.` when the task ran more than one planner."""
    rows = [{k: _number(v) for k, v in r.items()} for r in _read_csv(out / "metrics.csv")]
    planners = list(dict.fromkeys(str(r["planner"]) for r in rows))
    result: dict[str, Any] = {}
    for pl in planners:
        rs = [r for r in rows if str(r["planner"]) == pl]
        pre = f"{pl}." if len(planners) > 1 else ""
        clear = [v for v in (_to_float(r["min_clearance_m"]) for r in rs) if math.isfinite(v)]
        result.update({
            f"{pre}runs": len(rs),
            f"{pre}success_rate": _mean([r["success"] for r in rs]),
            f"{pre}collision_rate": _mean([r["collision"] for r in rs]),
            f"{pre}min_clearance_m": min(clear) if clear else math.nan,
            f"{pre}mean_clearance_m": _mean(clear),
            f"{pre}path_length_m": _mean([r["path_length_m"] for r in rs]),
            f"{pre}time_to_goal_s": _mean([r["time_to_goal_s"] for r in rs]),
        })
    return result


METRICS_READERS: dict[str, Callable[[Path], dict[str, Any]]] = {
    "compensate": metrics_compensate,
    "plan": metrics_plan,
    "detect": metrics_json,
    "report": metrics_json,
}


SUMMARY_METRICS: dict[str, tuple[str, ...]] = {
    "detect": ("event.precision", "event.recall", "event.f1", "object.precision", "object.recall",
               "object.false_per_s", "first_detection_range_m", "position_error_m.median"),
    "plan": ("success_rate", "collision_rate", "min_clearance_m", "time_to_goal_s"),
}
"""Default metric columns of `summary.md` per stage (the grid's `summary:` overrides); a stage not
listed here shows its first `SUMMARY_MAX` metrics."""
SUMMARY_MAX = 8


def default_summary_metrics(stage: str, metrics: list[str]) -> list[str]:
    """The stage's default summary columns among `metrics` (all metrics for compensate, up to SUMMARY_MAX)."""
    if stage in SUMMARY_METRICS:
        picked = [m for m in SUMMARY_METRICS[stage] if m in metrics]
        picked += [m for m in metrics if any(m.endswith("." + k) for k in SUMMARY_METRICS[stage])
                   and m not in picked]  # plan with several planners: `apf.success_rate`
        if picked:
            return picked
    return metrics[:SUMMARY_MAX] if stage != "compensate" else metrics


def read_metrics(stage: str, out: Path) -> dict[str, Any]:
    """The metrics of a finished task's output folder, by its stage's reader."""
    return METRICS_READERS.get(stage, metrics_json)(out)


# --- rows and tables -------------------------------------------------------------------------------

def task_row(task: Task, digest: str, out: str) -> dict[str, Any]:
    """The parameter part of a task's row (metrics, runtime and status are added by the run)."""
    log = task.log
    return {
        "task": digest, "stage": task.stage, "log": log.path if log else "",
        "sim_scenario": log.scenario if log and log.simulated else "",
        "sim_seed": log.seed if log and log.simulated else "",
        "sim_duration_s": (log.duration_s if log.duration_s is not None else "") if log and log.simulated else "",
        **{k: _cell(v) for k, v in task.params().items()},
        "out": out,
    }


def _cell(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return v


def columns(rows: Iterable[dict[str, Any]], params: list[str]) -> list[str]:
    """Row columns: identity, parameters, metrics (first-seen order), then runtime, status, error, out."""
    cols = list(ROW_FRONT) + [p for p in params if p not in ROW_FRONT]
    for r in rows:
        for k in r:
            if k not in cols and k not in ROW_BACK:
                cols.append(k)
    return cols + list(ROW_BACK)


def swept_columns(rows: list[dict[str, Any]], params: list[str]) -> list[str]:
    """The columns that take more than one value over `rows`: the log (or simulator scenario, seed,
    duration) and the parameters, in that order."""
    simulated = any(r.get("sim_scenario") for r in rows)
    recorded = any(not r.get("sim_scenario") for r in rows)
    cands = (["log"] if recorded else []) + (["sim_scenario", "sim_seed", "sim_duration_s"] if simulated else [])
    cands += [p for p in params if p not in cands]
    return [c for c in cands if len({format_cell(r.get(c)) for r in rows}) > 1]


def metric_names(rows: list[dict[str, Any]], params: list[str]) -> list[str]:
    skip = set(ROW_FRONT) | set(ROW_BACK) | set(params)
    return [c for c in columns(rows, params) if c not in skip]


def format_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return "nan" if math.isnan(v) else format(v, ".9g")
    return str(v)


def summary_tables(rows: list[dict[str, Any]], swept: list[str], metrics: list[str]) -> dict[str, list[dict[str, Any]]]:
    """Per swept parameter: one row per value with the task counts and the mean of each metric over
    the tasks that finished (`ok` or `cached`)."""
    tables: dict[str, list[dict[str, Any]]] = {}
    for p in swept:
        values = list(dict.fromkeys(format_cell(r.get(p)) for r in rows))
        table = []
        for value in values:
            rs = [r for r in rows if format_cell(r.get(p)) == value]
            good = [r for r in rs if r.get("status") != STATUS_FAILED]
            entry: dict[str, Any] = {p: value, "tasks": len(rs), "failed": len(rs) - len(good)}
            for m in metrics:
                entry[m] = _mean([_to_float(r.get(m)) for r in good])
            table.append(entry)
        tables[p] = table
    return tables


def _to_float(v: Any) -> float:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def summary_markdown(rows: list[dict[str, Any]], swept: list[str], metrics: list[str], title: str) -> str:
    """`summary.md`: counts, one table per swept parameter (mean of each metric per value), the failures."""
    n_fail = sum(r.get("status") == STATUS_FAILED for r in rows)
    n_cached = sum(r.get("status") == STATUS_CACHED for r in rows)
    counts = (f"{len(rows)} tasks: {len(rows) - n_fail - n_cached} run, {n_cached} cached, {n_fail} failed. "
              "Means over the tasks that finished.")
    lines = [f"# {title}", "", counts, ""]
    numeric = [m for m in metrics if any(math.isfinite(_to_float(r.get(m))) for r in rows)]
    for p, table in summary_tables(rows, swept, numeric).items():
        head = [p, "tasks", "failed", *numeric]
        lines += [f"## {p}", "", "| " + " | ".join(head) + " |",
                  "|---|" + "---:|" * (len(head) - 1)]
        for entry in table:
            cells = [str(entry[p]), str(entry["tasks"]), str(entry["failed"])]
            cells += [_short(entry[m]) for m in numeric]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    if not swept:
        lines += ["(no parameter takes more than one value)", ""]
    failed = [r for r in rows if r.get("status") == STATUS_FAILED]
    if failed:
        lines += ["## Failed tasks", ""]
        lines += [f"- `{r['task']}` ({_describe(r, swept)}): {r.get('error', '')}" for r in failed]
        lines.append("")
    return "\n".join(lines) + "\n"


def _describe(row: dict[str, Any], swept: list[str]) -> str:
    return ", ".join(f"{p}={format_cell(row.get(p))}" for p in swept) or row.get("log", "")


def _short(v: float) -> str:
    if not math.isfinite(v):
        return "–"
    return format(v, ".4g")


def same_results(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    """Rows equal except runtime and ok/cached status (for comparing a run with a serial or resumed one)."""
    def key(rows: list[dict[str, Any]]) -> list[dict[str, str]]:
        return [{k: format_cell(v) for k, v in r.items()
                 if k != "runtime_s" and not (k == "status" and v in (STATUS_OK, STATUS_CACHED))}
                for r in sorted(rows, key=lambda r: r["task"])]
    return key(a) == key(b)
