"""Simulator benchmark: `ball` generation time and peak memory, event rates per `sequences` segment.

Targets (issue "Simulator"): `ball`, 10 s, default camera, in at most 60 s on a 2-core machine, peak
memory under 1.5 GB, memory independent of duration. The generation runs `evproc simulate` in a
subprocess (so its memory is measured alone); peak memory is the largest resident set of that
process tree's members (`ru_maxrss` of the waited-for children).
"""

from __future__ import annotations

import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evproc.bench import BenchRow


def _generate(duration_s: float, out: Path) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of `evproc simulate --scenario ball` in a subprocess."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "evproc.cli.main", "simulate", "--scenario", "ball", "--duration",
                    str(duration_s), "--out", str(out), "--force"], check=True, capture_output=True)
    wall = time.perf_counter() - t0
    peak_kb = max(before, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    return wall, peak_kb / 1024.0


class _Discard:
    def __getattr__(self, name: str):  # every write_* is a no-op
        return lambda *args, **kwargs: None


def run(quick: bool) -> list[BenchRow]:
    from evproc.sim.run import simulate

    rows: list[BenchRow] = []
    duration = 2.0 if quick else 10.0
    with tempfile.TemporaryDirectory() as tmp:
        wall, peak_mb = _generate(duration, Path(tmp) / "ball.mcap")
        size_mb = (Path(tmp) / "ball.mcap").stat().st_size / 2**20
    rows.append(BenchRow("sim", f"ball {duration:g} s: generation time", wall, "s",
                         target=f"<= {60 * duration / 10:g} s (60 s per 10 s)"))
    rows.append(BenchRow("sim", f"ball {duration:g} s: real-time factor", wall / duration, "x"))
    rows.append(BenchRow("sim", f"ball {duration:g} s: peak memory (largest process)", peak_mb, "MB", target="< 1536 MB"))
    rows.append(BenchRow("sim", f"ball {duration:g} s: MCAP size", size_mb, "MB"))
    seq_s = 6.0 if quick else 12.0
    summary = simulate("sequences", _Discard(), duration_s=seq_s, seed=0)
    for name, n in summary.segment_events.items():
        secs = summary.segment_s.get(name, 0.0)
        if secs > 0.5:
            rows.append(BenchRow("sim", f"sequences {name}: event rate", n / secs / 1e6, "Mev/s"))
    return rows


if __name__ == "__main__":
    for row in run("--quick" in sys.argv):
        print(f"{row.name:<50} {row.value:10.3f} {row.unit:<6} {row.target or ''}")
