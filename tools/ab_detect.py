"""Interleaved A/B timing of `evproc detect` between two checkouts (this machine's speed drifts by
±20 % within minutes: compare in pairs, not run against run).

    git worktree add /tmp/old REV
    python tools/ab_detect.py /tmp/old datasets/ball_s101.mcap --pairs 8

Each run is the console script's entry point (`console_main`; `main` in older checkouts) on
`detect LOG`, started in the checkout's folder, so that its own `evproc` is imported (the folder
comes first on `sys.path`;
`PYTHONPATH` from elsewhere would import this checkout's). Reports `elapsed_s` of `summary.json`:
medians, and the paired differences (new − old). Remove the worktree afterwards
(`git worktree remove /tmp/old`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def elapsed(checkout: Path, log: Path, out: Path, extra: list[str]) -> float:
    code = "from evproc.cli import main as m; getattr(m, 'console_main', m.main)()"
    subprocess.run([sys.executable, "-c", code, "detect", str(log), "--out", str(out), "--force", *extra],
                   cwd=checkout, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return float(json.loads((out / "summary.json").read_text())["elapsed_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path, help="the other checkout (e.g. a git worktree)")
    ap.add_argument("log", type=Path)
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("extra", nargs="*", help="more options for evproc detect (after --, e.g. -- --depth-cue)")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)  # (argparse gives options after -- to no positional)
    a = ap.parse_args(argv[:cut])
    a.extra = a.extra + argv[cut + 1:]
    log = a.log.resolve()
    for path, what in ((a.old / "evproc", "a checkout (no evproc/ in it)"), (log, "a log")):
        if not path.exists():
            sys.exit(f"ab_detect: {path.parent if what.startswith('a checkout') else path}: not {what}")
    times: dict[str, list[float]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(a.pairs):
            order = ["old", "new"] if k % 2 == 0 else ["new", "old"]
            for name in order:
                checkout = a.old.resolve() if name == "old" else HERE
                try:
                    times[name].append(elapsed(checkout, log, Path(tmp) / name, a.extra))
                except subprocess.CalledProcessError as exc:
                    sys.exit(f"ab_detect: evproc detect failed in {checkout} (exit {exc.returncode}); run it there by hand")
    for name, t in times.items():
        print(f"{name}: median {statistics.median(t):.3f} s, min {min(t):.3f} s  ({' '.join(f'{x:.3f}' for x in t)})")
    diff = [n - o for o, n in zip(times["old"], times["new"], strict=True)]
    faster = sum(d < 0 for d in diff)
    print(f"new - old: paired median {statistics.median(diff):+.3f} s, {faster} of {len(diff)} pairs faster")


if __name__ == "__main__":
    main()
