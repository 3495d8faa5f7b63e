"""Timeline of one `evproc detect` run in the main process (README, detect speed).

Runs `evproc.cli.main.main(argv)` in this process with the reader process's window generator and
`EarlyReader` wrapped, and prints on stderr when, from this script's first line, evproc's imports
were done, the early reader was forked, the first window was asked for and received, the last
window received (with the time spent inside the generator: receiving and waiting) and the command
done. Developer tool: it wraps private functions of `evproc.reader_process`.

    .venv/bin/python tools/timeline_detect.py detect datasets/ball_s101.mcap --out /tmp/t --force
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import sys  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from typing import Any  # noqa: E402

marks: list[tuple[str, float]] = []


def mark(name: str) -> None:
    marks.append((name, time.perf_counter() - T0))


def main(argv: list[str]) -> None:
    import evproc.cli.main as cli_main
    import evproc.pipeline  # noqa: F401  (what `detect` imports)
    import evproc.reader_process as rp

    mark("evproc imported")
    windows = rp._windows

    def timed_windows(*args: Any, **kwargs: Any) -> Iterator[Any]:
        mark("first window asked for")
        gen = windows(*args, **kwargs)
        inside, n = 0.0, 0
        while True:
            t = time.perf_counter()
            try:
                w = next(gen)
            except StopIteration:
                break
            inside += time.perf_counter() - t
            if n == 0:
                mark("first window received")
            n += 1
            yield w
        mark(f"last window received ({n} windows; {inside * 1e3:.1f} ms inside the generator)")

    early_init = rp.EarlyReader.__init__

    def timed_early_init(self: Any, *args: Any, **kwargs: Any) -> None:
        early_init(self, *args, **kwargs)
        mark("early reader forked")

    rp._windows = timed_windows
    rp.EarlyReader.__init__ = timed_early_init
    try:
        cli_main.main(argv)
    except SystemExit as exc:
        mark(f"command done (exit {exc.code})")
    else:
        mark("command done")
    for name, t in marks:
        print(f"{t * 1e3:8.1f} ms  {name}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1:])
