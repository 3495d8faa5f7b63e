"""Atomic outputs: write into a hidden temporary sibling, move into place only on success.

An interrupted or failed run leaves nothing at the final path; an existing output is replaced only
when `overwrite` is set (the CLI's `--force`).
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from evproc.errors import OutputError


def _missing_folders(folder: Path) -> list[Path]:
    """The folders of `folder`'s path that do not exist yet, outermost first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing[::-1]


TMP_SUFFIX = ".evproc-tmp"
"""Suffix of the hidden temporary sibling an output is written into (`.<name>.<random><suffix>`)."""
_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)
"""Write errors that are the output's (a full disk or quota, a too large file, a read-only disk)."""
OUTPUT_MARKERS = ("config.yaml", "metadata.yaml")
"""A folder holding one of these was written by evproc (its outputs carry the resolved
`config.yaml`; a ROS 2 bag its `metadata.yaml`): `--force` may replace it."""


def _check_replaceable(final: Path) -> None:
    """`final` exists: raise `OutputError` unless `--force` may replace it, i.e. it is a file, a
    symbolic link (the link is replaced, not its target), an empty folder or an evproc output
    folder. Never a device, pipe or socket, nor a folder of other files (`--out ~` must not
    delete a home folder)."""
    if final.is_symlink() or final.is_file():
        return
    if final.is_dir():
        if any(True for _ in final.iterdir()) and not any((final / m).is_file() for m in OUTPUT_MARKERS):
            raise OutputError(f"is a folder that evproc did not write (no {' or '.join(OUTPUT_MARKERS)}): "
                              "not overwritten; remove it or choose another output", final)
        return
    raise OutputError("is not a regular file or folder (a device, pipe or socket): not overwritten", final)


def _resolved(path: Path) -> Path | None:
    """`path.resolve()`, None where it cannot be (a loop of symbolic links: a RuntimeError)."""
    try:
        return path.resolve()
    except (RuntimeError, OSError):
        return None


def _check_not_input(final: Path, inputs: Iterable[str | Path]) -> None:
    """Raise `OutputError` if `final` is one of `inputs` or a folder holding one, or is a loop of
    symbolic links (an input that is one is left to its reader, which says so)."""
    out = _resolved(final)
    if out is None:
        raise OutputError("is a symbolic link that cannot be followed (a loop of links)", final)
    for item in inputs:
        src = _resolved(Path(item))
        if src is None:
            continue
        if out == src or out in src.parents:
            raise OutputError(f"is {'the' if out == src else 'a folder holding the'} input {item}: not overwritten",
                              final)


def _check_existing(final: Path, overwrite: bool, inputs: Iterable[str | Path], exists: str) -> bool:
    """Whether `final` exists; `OutputError` if it is or holds one of `inputs`, or exists and may
    not be replaced (not `overwrite`: the message `exists`; else `_check_replaceable`)."""
    _check_not_input(final, inputs)
    if not (final.exists() or final.is_symlink()):
        return False
    if not overwrite:
        raise OutputError(exists, final)
    _check_replaceable(final)
    return True


def check_writable(final: Path, overwrite: bool, inputs: Iterable[str | Path] = ()) -> None:
    """Raise `OutputError` if `final` exists (and not `overwrite`, or it may not be replaced:
    `_check_replaceable`), is or holds one of `inputs` (the run's logs), or its folder could not be
    made or written. Creates nothing (a run that fails later leaves no empty folders behind)."""
    _check_existing(final, overwrite, inputs, "exists already (use --force to overwrite)")
    parent = final.parent
    missing = _missing_folders(parent)
    existing = missing[0].parent if missing else parent
    if not existing.is_dir():
        raise OutputError(f"cannot create the output folder: {existing} is not a folder", parent)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise OutputError("output folder is not writable", existing)


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Ctrl-C and SIGTERM held back until the block is done, then acted on as they would have
    been: the commit of an output (old one aside, new one in, temporaries gone) is not cut in two.
    Only the main thread can change handlers; elsewhere nothing is deferred. Handlers set outside
    Python (`getsignal` None) are left alone: they could not be restored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = (signal.SIGINT, signal.SIGTERM)
    got: list[int] = []
    previous: dict[int, Any] = {}

    def note(signum: int, _frame: object) -> None:
        got.append(signum)

    try:
        for sig in signals:
            if signal.getsignal(sig) is not None:
                previous[sig] = signal.signal(sig, note)
        yield
    finally:
        # blocked while the handlers go back, so that none arrives with half of them restored
        signal.pthread_sigmask(signal.SIG_BLOCK, signals)
        try:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, signals)
        for sig in dict.fromkeys(got):
            signal.raise_signal(sig)


@contextlib.contextmanager
def atomic_output(final: str | Path, overwrite: bool = False, inputs: Iterable[str | Path] = ()) -> Iterator[Path]:
    """Yield a temporary path with `final`'s name; on success move it to `final` (file or folder).
    `inputs`: paths the output must neither be nor hold (`check_writable`)."""
    final = Path(final)
    inputs = list(inputs)
    check_writable(final, overwrite, inputs)
    created = _missing_folders(final.parent)  # made here, removed again if the run fails
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=TMP_SUFFIX, dir=final.parent))
    except OSError as exc:
        _remove_empty(created)
        raise OutputError(f"cannot write in the output folder: {exc.strerror}", final.parent) from None
    tmp = tmpdir / final.name
    done = keep = False
    try:
        try:
            yield tmp
        except OSError as exc:
            if exc.errno in _FULL:  # the output's disk, whichever write found it
                raise OutputError(f"cannot write: {exc.strerror}", final) from None
            raise
        if not tmp.exists():
            raise OutputError("nothing was written", final)
        with _signals_deferred():
            aside = None  # checked again: the output may have appeared or changed meanwhile
            if _check_existing(final, overwrite, inputs, "appeared while writing (use --force to overwrite)"):
                if tmp.is_dir() != (final.is_dir() and not final.is_symlink()):
                    what = "a folder" if tmp.is_dir() else "a file"
                    raise OutputError(f"the output is {what}, unlike what is there: not overwritten", final)
                aside = tmpdir / f"{final.name}.replaced"  # removed with the temporaries
                try:
                    os.replace(final, aside)
                except OSError as exc:
                    raise OutputError(f"cannot move the old output aside: {exc.strerror}", final) from None
            try:
                os.replace(tmp, final)
            except OSError as exc:
                why = f"cannot move the new output into place: {exc.strerror}"
                if aside is not None:  # the old output back where it was
                    try:
                        os.replace(aside, final)
                    except OSError:
                        keep = True  # the old output is in the temporary folder: not removed
                        raise OutputError(f"{why}; nor the old one back: it is in {aside}", final) from None
                raise OutputError(why, final) from None
            done = True
            shutil.rmtree(tmpdir, ignore_errors=True)
    finally:
        if not keep:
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


def remove_stale_temporaries(folder: Path) -> int:
    """Remove the temporaries (`.*` + `TMP_SUFFIX`) an interrupted run left in `folder` (killed
    before it could clean up); returns how many. Only for folders a single run owns (a sweep's `runs/`)."""
    n = 0
    for path in folder.glob(f".*{TMP_SUFFIX}"):
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
            n += 1
    return n
