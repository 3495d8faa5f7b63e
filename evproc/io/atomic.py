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


def _missing_folders(folder: Path) -> list[Path]:
    """The folders of `folder`'s path that do not exist yet, outermost first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing[::-1]


def check_writable(final: Path, overwrite: bool) -> None:
    """Raise `OutputError` if `final` exists (and not `overwrite`) or its folder could not be made
    or written. Creates nothing (a run that fails later leaves no empty folders behind)."""
    if final.exists() and not overwrite:
        raise OutputError("exists already (use --force to overwrite)", final)
    parent = final.parent
    missing = _missing_folders(parent)
    existing = missing[0].parent if missing else parent
    if not existing.is_dir():
        raise OutputError(f"cannot create the output folder: {existing} is not a folder", parent)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError("output folder is not writable", existing)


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
    created = _missing_folders(final.parent)  # made here, removed again if the run fails
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".evproc-tmp", dir=final.parent))
    except OSError as exc:
        _remove_empty(created)
        raise OutputError(f"cannot write in the output folder: {exc.strerror}", final.parent) from None
    tmp = tmpdir / final.name
    done = False
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError("nothing was written", final)
        if final.exists():
            if not overwrite:
                raise OutputError("appeared while writing (use --force to overwrite)", final)
            _remove(final)
        os.replace(tmp, final)
        done = True
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
        if not done:
            _remove_empty(created)


def _remove_empty(folders: list[Path]) -> None:
    """Remove `folders` (outermost first) where they are still empty, innermost first."""
    for folder in reversed(folders):
        try:
            folder.rmdir()
        except OSError:
            return
