"""Run the CLI in-process through `main` (what the console script runs, without its allocator setting and immediate exit: `console_main`), capturing exit code and output."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

from evproc.cli.main import main


def run(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main([str(a) for a in args])
        except SystemExit as exc:
            code = int(exc.code or 0)
    return code, out.getvalue(), err.getvalue()


def full_disk_on(monkeypatch, module, name: str, folder: Path | None = None) -> None:
    """`open` in `module` (where the output folders are set up) fails with ENOSPC for a file called `name` (in `folder`, if given)."""
    import builtins
    import errno

    real = builtins.open

    def fake(file, *args, **kwargs):
        p = Path(file)
        if p.name == name and (folder is None or p.parent.name == folder.name):
            raise OSError(errno.ENOSPC, "No space left on device", str(p))
        return real(file, *args, **kwargs)

    monkeypatch.setattr(module, "open", fake, raising=False)


def check_full_disk_left_nothing(code: int, err: str, out: Path, parent: Path) -> None:
    """A command that hit a full disk (`full_disk_on`) while setting up `out`: exit 3, one line
    naming it, no traceback, and nothing left in `parent` (no output, no hidden temporary)."""
    assert code == 3 and "No space left on device" in err and "Traceback" not in err and "internal" not in err
    assert not out.exists() and not [p for p in parent.iterdir() if p.name.startswith(".")]
