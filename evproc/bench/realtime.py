"""Whole `evproc detect` against real time (issue 5: a 10 s log at least 10× faster than real time).

A `ball` flight (seed 101, the scenario's default 10 s; 1 s with `quick`) is simulated first and
not timed. Then `evproc detect` runs on it in its own process, `ROUNDS` times each way, alternating:
as it runs by default (the log read in a second process) and in one process
(`compensation.read_ahead_process: false`, as on a sweep worker). Two figures per run: the
command's own `elapsed_s` (`summary.json`: from opening the log to the written outputs) and the
wall time of the whole process (interpreter start and imports included). The best and the median
run are reported: the machine is shared, and the best is the run least disturbed.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evproc.bench import BenchRow

ROUNDS = 5
"""Runs of each variant (1 with `quick`)."""
TARGET = ">= 10x real time"


def _evproc(args: list[str]) -> float:
    """Run `evproc ARGS` in a subprocess; its wall time in seconds (raises on failure)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "evproc.cli.main", *args], capture_output=True, text=True)
    wall_s = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"evproc {' '.join(args)} failed: {proc.stderr.strip()}")
    return wall_s


def run(quick: bool = False) -> list[BenchRow]:
    duration_s = 1.0 if quick else 10.0
    with tempfile.TemporaryDirectory(prefix="evproc-bench-realtime-") as tmp:
        root = Path(tmp)
        log = root / "ball.mcap"
        _evproc(["simulate", "--scenario", "ball", "--seed", "101", "--duration", str(duration_s), "--out", str(log)])
        one_process = root / "one_process.yaml"
        one_process.write_text("compensation:\n  read_ahead_process: false\n")
        variants = {"reader process": [], "one process": ["--config", str(one_process)]}
        runs: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
        outputs: dict[str, bytes] = {}
        for _ in range(1 if quick else ROUNDS):
            for name, extra in variants.items():
                out = root / name.replace(" ", "_")
                wall_s = _evproc(["detect", str(log), "--out", str(out), "--force", *extra])
                summary = json.loads((out / "summary.json").read_text())
                runs[name].append((float(summary["elapsed_s"]), wall_s))
                outputs[name] = (out / "detections.csv").read_bytes()
        if outputs["reader process"] != outputs["one process"]:
            raise RuntimeError("evproc detect gave different detections with and without the reader process")
    rows = []
    for name, timings in runs.items():
        elapsed = sorted(e for e, _w in timings)
        walls = sorted(w for _e, w in timings)
        best, median = elapsed[0], statistics.median(elapsed)
        rows.append(BenchRow(
            "realtime", f"evproc detect, {duration_s:g} s ball log, {name}: elapsed_s, best of {len(timings)}",
            best, "s", f"median {median:.2f} s ({duration_s / median:.1f}x)", duration_s / best, TARGET))
        rows.append(BenchRow(
            "realtime", f"the same, whole process (interpreter start and imports included), best of {len(timings)}",
            walls[0], "s", f"median {statistics.median(walls):.2f} s ({duration_s / statistics.median(walls):.1f}x)",
            duration_s / walls[0], TARGET))
    return rows
