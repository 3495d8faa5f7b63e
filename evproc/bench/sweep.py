"""Sweep benchmark (issue 10): a grid of 8 `detect` tasks run one after another in this process and
on a local Dask cluster of 2 worker processes, in the same run; target: parallel ≤ 0.65 × serial.

The log (simulated `ball`, seed 100, the scenario's default 10 s; 1.5 s with `quick`) is generated
first and not timed (shorter logs make the cluster's fixed start, ~1 s, weigh more: 3 s logs gave
0.71x with the start, 0.61x without). The 8 tasks are the 4 compensation methods × the `adaptive`
and `fixed` thresholds on it. "One after another" is the grid with `--no-share-reads` in this
process: each task an `evproc detect` run, reading the log in its second process. Then:
- the sweep as it runs by default: the tasks on the log in 2 groups of 4, each group reading it once
  (`read_groups`);
- the sweep with every task reading the log itself (`--no-share-reads`), as 8 tasks on 8 different
  logs would: the speed-up of the scheduler alone;
- one after another, one process per task (`compensation.read_ahead_process: false`, as on a Dask
  worker): `evproc detect` alone uses both cores, so this is the other baseline.
Each is run `ROUNDS` times, alternating, and the best time counts. The parallel times include
starting and stopping the cluster; the row `tasks only` leaves that out (time from the first
submission to the last result, as `sweep.json` minus the cluster's start). All sweeps must give the
same rows, or the benchmark raises.
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

from evproc.bench import BenchRow

TARGET = "<= 0.65x serial"
ROUNDS = 2
"""Serial and parallel sweeps alternate this many times (1 with `quick`); the best time of each counts."""
GRID = """stage: detect
logs: [{log}]
options:
  method: [none, linear, nonlinear, rigid]
  threshold: [adaptive, fixed]
"""


def _sweep(grid_path: Path, out: Path, runner, share_reads: bool) -> tuple[list[dict], float, float]:
    """→ (rows, wall seconds including the runner's start and stop, seconds of the tasks alone)."""
    from evproc.cli.sweep import load_grid, run_sweep

    grid = load_grid(grid_path, out / "logs")
    t0 = time.perf_counter()
    with runner:
        rows, info = run_sweep(grid, out, runner, resume=False, title=grid_path.name, progress_stream=io.StringIO(),
                               share_reads=share_reads)
    return rows, time.perf_counter() - t0, info["elapsed_s"]


def _same_metrics(a: list[dict], b: list[dict]) -> bool:
    """The same metrics per (method, threshold), whatever the configuration hash."""

    def key(rows: list[dict]) -> dict:
        return {(r.get("method"), r.get("threshold")): {k: v for k, v in r.items() if k.startswith(("event.", "object."))}
                for r in rows}

    return key(a) == key(b)


def run(quick: bool = False) -> list[BenchRow]:
    from evproc.cli.sweep import DaskRunner, SerialRunner, generate_log
    from evproc.sweep import STATUS_OK, same_results

    duration = 1.5 if quick else 10.0
    with tempfile.TemporaryDirectory(prefix="evproc-bench-sweep-") as tmp:
        root = Path(tmp)
        log = root / "ball.mcap"
        made = generate_log({"path": str(log), "scenario": "ball", "seed": 100, "duration_s": duration,
                             "sim_hash": "bench", "config_yaml": None, "band_workers": None})
        if "error" in made:
            raise RuntimeError(made["error"])
        grid = root / "grid.yaml"
        grid.write_text(GRID.format(log=log))
        grid_single = root / "grid_single.yaml"
        grid_single.write_text(GRID.format(log=log) + "config:\n  compensation.read_ahead_process: false\n")
        # rounds of all four, the best of each: the machine is shared, and the best time is the one
        # least disturbed by other work
        runs = (("serial", SerialRunner, grid, False), ("dask", lambda: DaskRunner(2, None), grid, True),
                ("dask_separate", lambda: DaskRunner(2, None), grid, False),
                ("single", SerialRunner, grid_single, False))
        best: dict[str, tuple[list[dict], float, float]] = {}
        for k in range(1 if quick else ROUNDS):
            for name, make, g, share in runs:
                rows, wall_s, tasks_s = _sweep(g, root / f"{name}{k}", make(), share)
                if name not in best or wall_s < best[name][1]:
                    best[name] = (rows, wall_s, tasks_s)
        serial_rows, serial_s, serial_tasks_s = best["serial"]
        if not all(r["status"] == STATUS_OK for r in serial_rows) or len(serial_rows) != 8:
            bad = next((r for r in serial_rows if r["status"] != STATUS_OK), {})
            raise RuntimeError(f"a benchmark task failed: {bad.get('error')}")
        for name in ("dask", "dask_separate"):
            if not same_results(serial_rows, best[name][0]):
                raise RuntimeError(f"the serial sweep and the {name} sweep gave different rows")
        if not _same_metrics(serial_rows, best["single"][0]):
            raise RuntimeError("the serial sweeps with and without the reader process gave different metrics")
    _, par_s, par_tasks_s = best["dask"]
    sep_rows, sep_s, _ = best["dask_separate"]
    single_s = best["single"][1]
    ref = f"8 detect tasks one after another (plain `evproc detect` runs): {serial_s:.1f} s"
    task_serial = sum(float(r["runtime_s"]) for r in serial_rows) / len(serial_rows)
    task_sep = sum(float(r["runtime_s"]) for r in sep_rows) / len(sep_rows)
    return [
        BenchRow("sweep", f"8 detect tasks ({duration:g} s ball log), 2 Dask workers, 2 groups of 4 sharing a read, "
                 "incl. cluster start", par_s, "s", ref, par_s / serial_s, TARGET),
        BenchRow("sweep", "the same, tasks only (from the first submission to the last result)", par_tasks_s, "s",
                 f"serial tasks only: {serial_tasks_s:.1f} s", par_tasks_s / serial_tasks_s, TARGET),
        BenchRow("sweep", "8 detect tasks, 2 Dask workers, every task reading the log itself "
                 "(--no-share-reads, as on 8 logs), incl. cluster start", sep_s, "s", ref, sep_s / serial_s, TARGET),
        BenchRow("sweep", "the same, against 8 tasks one after another, one process each", sep_s, "s",
                 f"8 detect tasks one after another, reader process off: {single_s:.1f} s", sep_s / single_s, TARGET),
        # > 1: the two workers slow each other down (shared cores, other load on the machine)
        BenchRow("sweep", "mean runtime of one task on a worker (--no-share-reads)", task_sep, "s",
                 f"in the serial run: {task_serial:.2f} s", task_sep / task_serial, None),
    ]
