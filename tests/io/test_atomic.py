"""Atomic outputs (`evproc.io.atomic`): nothing half-written, nothing replaced without `--force`,
and with it only what evproc may replace."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from evproc.errors import OutputError
from evproc.io.atomic import atomic_output, check_writable


def _write_folder(final, overwrite=True):
    with atomic_output(final, overwrite=overwrite) as tmp:
        tmp.mkdir()
        (tmp / "config.yaml").write_text("a: 1\n")


def test_a_failed_run_leaves_nothing_and_an_existing_output_needs_force(tmp_path):
    final = tmp_path / "new" / "out"
    with pytest.raises(RuntimeError), atomic_output(final) as tmp:
        tmp.mkdir()
        raise RuntimeError
    assert not (tmp_path / "new").exists()  # the folders it made are gone too
    _write_folder(final, overwrite=False)
    with pytest.raises(OutputError, match="exists already"):
        check_writable(final, overwrite=False)
    _write_folder(final)  # an evproc output folder: replaced with --force
    assert sorted(p.name for p in final.parent.iterdir()) == ["out"]


def test_force_replaces_files_links_and_empty_or_evproc_folders(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("old")
    with atomic_output(f, overwrite=True) as tmp:
        tmp.write_text("new")
    assert f.read_text() == "new"
    target = tmp_path / "target.txt"
    target.write_text("keep")
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    with atomic_output(link, overwrite=True) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "keep" and not link.is_symlink() and link.read_text() == "new"
    empty = tmp_path / "empty"
    empty.mkdir()
    _write_folder(empty)
    assert (empty / "config.yaml").is_file()


def test_force_never_replaces_a_folder_of_other_files(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    (home / "thesis.tex").write_text("years of work")
    with pytest.raises(OutputError, match="did not write"):
        check_writable(home, overwrite=True)
    with pytest.raises(OutputError, match="did not write"):
        _write_folder(home)
    assert (home / "thesis.tex").read_text() == "years of work"


def test_force_never_replaces_a_folder_by_a_file_or_a_file_by_a_folder(tmp_path):
    out = tmp_path / "out"
    _write_folder(out)
    with pytest.raises(OutputError, match="the output is a file"), atomic_output(out, overwrite=True) as tmp:
        tmp.write_text("x")
    assert (out / "config.yaml").is_file()
    f = tmp_path / "f"
    f.write_text("data")
    with pytest.raises(OutputError, match="the output is a folder"):
        _write_folder(f)
    assert f.read_text() == "data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "out"]  # no temporary left


def test_force_never_replaces_a_pipe_or_socket(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="not a regular file or folder"):
        check_writable(fifo, overwrite=True)
    sock_path = tmp_path / "s"
    s = socket.socket(socket.AF_UNIX)
    try:
        s.bind(str(sock_path))
        with pytest.raises(OutputError, match="not a regular file or folder"):
            check_writable(sock_path, overwrite=True)
    finally:
        s.close()
    assert fifo.exists() and sock_path.exists()


def test_a_full_disk_is_an_output_error_naming_the_output(tmp_path):
    import errno

    final = tmp_path / "out.npz"
    with pytest.raises(OutputError, match="cannot write") as err, atomic_output(final):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert err.value.path == str(final) or str(err.value.path) == str(final)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing left
    with pytest.raises(OSError, match="other"), atomic_output(final):  # other errors are left as they are
        raise OSError(errno.EIO, "other")


def test_stale_temporaries_of_a_killed_run_are_removed(tmp_path):
    from evproc.io.atomic import TMP_SUFFIX, remove_stale_temporaries

    (tmp_path / f".abc.x1{TMP_SUFFIX}" / "abc").mkdir(parents=True)  # as a SIGKILL leaves it
    (tmp_path / "abc").mkdir()  # a finished output: kept
    (tmp_path / f"visible{TMP_SUFFIX}").mkdir()  # not hidden: not ours, kept
    assert remove_stale_temporaries(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["abc", f"visible{TMP_SUFFIX}"]


class _Stop(BaseException):
    pass


def _folder_output(final, text):
    with atomic_output(final, overwrite=True) as tmp:
        tmp.mkdir()
        (tmp / "config.yaml").write_text(text)
        (tmp / "data.csv").write_text(text)


def test_a_signal_during_the_commit_waits_until_the_output_is_in_place(tmp_path, monkeypatch):
    import signal

    import evproc.io.atomic as atomic

    final = tmp_path / "out"
    _folder_output(final, "old")
    real = os.replace
    calls = []

    def replace_then_signal(a, b):  # SIGTERM between moving the old output aside and the new one in
        calls.append((a, b))
        real(a, b)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGTERM)

    def on_term(signum, frame):
        raise _Stop()

    monkeypatch.setattr(atomic.os, "replace", replace_then_signal)
    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        with pytest.raises(_Stop):
            _folder_output(final, "new")
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert len(calls) == 2  # the signal did not cut the commit in two
    assert (final / "data.csv").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporaries, no old output


def test_a_failed_move_into_place_puts_the_old_output_back(tmp_path, monkeypatch):
    import evproc.io.atomic as atomic

    final = tmp_path / "out"
    _folder_output(final, "old")
    real = os.replace

    def second_fails(a, b):
        if str(a).endswith("out") and ".replaced" not in str(b) and ".replaced" not in str(a):
            raise OSError(5, "Input/output error")
        real(a, b)

    monkeypatch.setattr(atomic.os, "replace", second_fails)
    with pytest.raises(OutputError, match="cannot move the new output into place: Input/output error"):
        _folder_output(final, "new")
    assert (final / "data.csv").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_when_the_old_output_cannot_go_back_either_it_is_kept_and_named(tmp_path, monkeypatch):
    import evproc.io.atomic as atomic

    final = tmp_path / "out"
    _folder_output(final, "old")
    real = os.replace
    calls = []

    def only_the_first_works(a, b):
        calls.append(a)
        if len(calls) > 1:
            raise OSError(5, "Input/output error")
        real(a, b)

    monkeypatch.setattr(atomic.os, "replace", only_the_first_works)
    with pytest.raises(OutputError, match="nor the old one back: it is in ") as err:
        _folder_output(final, "new")
    kept = Path(str(err.value).split("it is in ")[1])
    assert (kept / "data.csv").read_text() == "old"  # not removed with the temporaries


def test_signal_handlers_are_restored_after_a_commit(tmp_path):
    import signal

    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    _folder_output(tmp_path / "out", "x")
    _folder_output(tmp_path / "out", "y")  # over an existing output
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
