"""Atomic outputs: write into a hidden temporary sibling, move into place only on success.

An interrupted or failed run leaves nothing at the final path; an existing output is replaced only
when `overwrite` is set (the CLI's `--force`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from evproc.errors import OutputError


def check_writable(final: Path, overwrite: bool) -> None:
    """Raise `OutputError` if `final` exists (and not `overwrite`) or its folder cannot be created."""
    if final.exists() and not overwrite:
        raise OutputError("exists already (use --force to overwrite)", final)
    parent = final.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the output folder: {exc.strerror}", parent) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError("output folder is not writable", parent)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextlib.contextmanager
def atomic_output(final: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path with `final`'s name; on success move it to `final` (file or folder)."""
    final = Path(final)
    check_writable(final, overwrite)
    try:
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".evproc-tmp", dir=final.parent))
    except OSError as exc:
        raise OutputError(f"cannot write in the output folder: {exc.strerror}", final.parent) from None
    tmp = tmpdir / final.name
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError("nothing was written", final)
        if final.exists():
            if not overwrite:
                raise OutputError("appeared while writing (use --force to overwrite)", final)
            _remove(final)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
