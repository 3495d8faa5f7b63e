"""Instructions per pass of `evproc detect`'s two halves, counted by valgrind (deterministic, unlike
this machine's timings, which drift by up to 2x within minutes).

    python tools/instructions.py datasets/ball_s101.mcap                 # this checkout
    python tools/instructions.py datasets/ball_s101.mcap --checkout /tmp/old

`read`: reading and synchronising the log into windows (what the reader process does); `main`:
compensation, detection, tracking and scoring of those windows (what the main process does, in
memory). Each stage runs in one process under `valgrind --tool=cachegrind --cache-sim=no`, once
with n and once with n + 1 passes: the difference is one pass, without the imports and the
opening. The checkout is imported from its own folder (first on `sys.path`), with one thread for
the numeric libraries, as `evproc` runs. Slow: about 1-2 minutes per stage and checkout. Needs
valgrind (Debian: `apt-get install valgrind`).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1"}

INNER = """
import dataclasses, sys
from evproc.config import Config
from evproc.io.reader import open_log
from evproc.pipeline import DetectionPipeline
stage, log, passes = sys.argv[1], sys.argv[2], int(sys.argv[3])
cfg = Config()
comp = dataclasses.replace(cfg.compensation, read_ahead_process=False)
with open_log(log, cfg.io) as L:
    first = DetectionPipeline(L, comp, cfg.detection, "nonlinear")
    if stage == "read":
        for _ in range(passes):
            for _w in first.compensation.synchronised():
                pass
    else:
        windows = list(first.compensation.synchronised())
        for _ in range(passes):
            p = DetectionPipeline(L, comp, cfg.detection, "nonlinear")
            p.compensation.source = iter(windows)
            for _r in p:
                pass
"""


def count(checkout: Path, stage: str, log: Path, passes: int) -> int:
    """Instructions of the whole process with `passes` passes of `stage`."""
    cmd = ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null",
           sys.executable, "-c", INNER, stage, str(log.resolve()), str(passes)]
    proc = subprocess.run(cmd, cwd=checkout, env={**os.environ, **ONE_THREAD}, capture_output=True, text=True)
    found = re.search(r"I\s+refs:\s+([\d,]+)", proc.stderr)
    if proc.returncode != 0 or not found:
        last = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        sys.exit(f"instructions: {stage} in {checkout} failed: {last[0]}")
    return int(found.group(1).replace(",", ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--checkout", type=Path, default=HERE, help="the checkout to count (default: this one)")
    ap.add_argument("--stage", choices=("read", "main"), action="append", help="default: both")
    a = ap.parse_args()
    if shutil.which("valgrind") is None:
        sys.exit("instructions: valgrind is not installed (Debian: apt-get install valgrind)")
    if not a.log.is_file():
        sys.exit(f"instructions: {a.log}: no such log")
    if not (a.checkout / "evproc").is_dir():
        sys.exit(f"instructions: {a.checkout}: not an evproc checkout (no evproc/ folder)")
    for stage in a.stage or ["read", "main"]:
        base = 0 if stage == "read" else 1  # (main: the windows are read once in both runs)
        one = count(a.checkout, stage, a.log, base + 1) - count(a.checkout, stage, a.log, base)
        print(f"{stage}: {one / 1e9:.3f} G instructions per pass ({a.checkout})")


if __name__ == "__main__":
    main()
