"""Sweep benchmark (issue 10): a grid of 8 `detect` tasks run one after another in this process and
on a local Dask cluster of 2 worker processes, in the same run; target: parallel ≤ 0.65 × serial.

The log (simulated `ball`, seed 100, the scenario's default 10 s; 1.5 s with `quick`) is generated
first and not timed (shorter logs make the cluster's fixed start, ~1 s, weigh more: 3 s logs gave
0.71x with the start, 0.61x without). The
8 tasks are the 4 compensation methods × the `adaptive` and `fixed` thresholds on it. Serial and
parallel sweeps alternate `ROUNDS` times and the best of each is reported. The parallel
time includes starting and stopping the cluster; the row `tasks only` leaves that out (time from
the first submission to the last result, as `sweep.json` minus the cluster's start). Both sweeps
must give the same rows, or the benchmark raises. A third, serial sweep runs each task in one
process (`compensation.read_ahead_process: false`, as on a Dask worker, where the reader process is
off): `evproc detect` alone uses both cores, reading in a second process, so "one after another"
has two baselines. The last row compares one task's runtime on a
worker with the serial one: above 1 the two workers slow each other down (a core shared with other
work), which bounds the speed-up whatever the scheduler does.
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


def _sweep(grid_path: Path, out: Path, runner) -> tuple[list[dict], float, float]:
    """→ (rows, wall seconds including the runner's start and stop, seconds of the tasks alone)."""
    from evproc.cli.sweep import load_grid, run_sweep

    grid = load_grid(grid_path, out / "logs")
    t0 = time.perf_counter()
    with runner:
        rows, info = run_sweep(grid, out, runner, resume=False, title=grid_path.name, progress_stream=io.StringIO())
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
        # rounds of serial then parallel, the best of each: the machine is shared, and the best
        # time is the one least disturbed by other work
        best: dict[str, tuple[list[dict], float, float]] = {}
        for k in range(1 if quick else ROUNDS):
            for name, runner, g in (("serial", SerialRunner(), grid), ("dask", DaskRunner(2, None), grid),
                                    ("single", SerialRunner(), grid_single)):
                rows, wall_s, tasks_s = _sweep(g, root / f"{name}{k}", runner)
                if name not in best or wall_s < best[name][1]:
                    best[name] = (rows, wall_s, tasks_s)
        serial_rows, serial_s, serial_tasks_s = best["serial"]
        par_rows, par_s, par_tasks_s = best["dask"]
        single_rows, single_s, _ = best["single"]
        if not (same_results(serial_rows, par_rows) and _same_metrics(serial_rows, single_rows)):
            raise RuntimeError("the serial and the parallel sweep gave different rows")
        if not all(r["status"] == STATUS_OK for r in serial_rows) or len(serial_rows) != 8:
            bad = next((r for r in serial_rows if r["status"] != STATUS_OK), {})
            raise RuntimeError(f"a benchmark task failed: {bad.get('error')}")
    ref = f"8 detect tasks one after another in this process: {serial_s:.1f} s"
    task_serial = sum(float(r["runtime_s"]) for r in serial_rows) / len(serial_rows)
    task_par = sum(float(r["runtime_s"]) for r in par_rows) / len(par_rows)
    return [
        BenchRow("sweep", f"8 detect tasks ({duration:g} s ball log), 2 Dask workers, incl. cluster start",
                 par_s, "s", ref, par_s / serial_s, TARGET),
        BenchRow("sweep", "the same, against 8 tasks one after another, one process each", par_s, "s",
                 f"8 detect tasks one after another, reader process off: {single_s:.1f} s", par_s / single_s, TARGET),
        BenchRow("sweep", "8 detect tasks, 2 Dask workers, tasks only", par_tasks_s, "s",
                 f"serial tasks only: {serial_tasks_s:.1f} s", par_tasks_s / serial_tasks_s, TARGET),
        # > 1: the two workers slow each other down (shared cores, other load on the machine)
        BenchRow("sweep", "mean runtime of one task on a worker", task_par, "s",
                 f"in the serial run: {task_serial:.2f} s", task_par / task_serial, None),
    ]
