"""The console script `evproc`: loads the CLI (click, the command table) inside the Ctrl-C
handling, so an interrupt while Python imports it ends as one later does: `evproc: interrupted`,
exit 130, no traceback (`evproc.cli.main.console_main` does the rest)."""

from __future__ import annotations

import os
import sys


def console_main() -> None:
    try:
        from evproc.cli.main import console_main as run
    except KeyboardInterrupt:
        try:
            sys.stderr.write("evproc: interrupted\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        os._exit(130)
    run()
