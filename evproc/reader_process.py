"""Reading a log in a second process: the synchronised windows of `pipeline.CompensationPipeline`
produced by a forked reader while this process computes (one core each).

The reader opens the log anew and sends, over a one-way pipe: `("window", Window, same_depth)`
(a depth frame already sent with the previous window is not sent again: `same_depth` says to
reuse it; two of five 10 ms windows share their 60 Hz frame, 173 kB each at 240×180), `("log",
LogRecord)` (its log records, re-emitted here through this process's handlers, so captured or
redirected logging sees them), and finally `("end", ReadStats, damage, SyncStats)` or `("error",
...)`. It sends from its one thread: the pipe's buffer, enlarged to `PIPE_BYTES`, is the
read-ahead (a few windows), so memory stays bounded. (Pickling in a sender thread fed by a
queue cost 0.45 s more CPU per 10 s of log than pickling in line: GIL hand-overs.) Either side's
death is seen by the other: here through the process sentinel and EOF on the pipe (an
`InputError`, never a hang), there through a broken pipe (it exits).
Used only where forking is safe: Linux, a process without other threads, not a daemon (a Dask
worker); elsewhere the caller reads in-process.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import os
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any

from evproc.errors import EvprocError, InputError

if TYPE_CHECKING:
    from evproc.io.reader import Log
    from evproc.sync import Synchronizer, Window

PIPE_BYTES = 1 << 20
"""Kernel buffer of the pipe (Linux `F_SETPIPE_SZ`; the default 64 kB when refused): the reader
process may be this far ahead of the computing one, about four 10 ms windows with depth."""


def can_fork() -> bool:
    """Fork only where it is safe: Linux, no other threads in this process, not a daemon process."""
    import multiprocessing

    return (sys.platform.startswith("linux") and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)  # fmt: skip


class _SendHandler(logging.Handler):
    """The reader's log records, formatted and sent."""

    def __init__(self, send: Callable[[tuple[str, Any]], None]) -> None:
        super().__init__()
        self.send = send

    def emit(self, record: logging.LogRecord) -> None:
        record.msg, record.args = record.getMessage(), None  # picklable whatever the arguments
        record.exc_info = record.exc_text = None
        self.send(("log", record))


def _reader_main(path: str, io_config: Any, kinds: tuple[str, ...], sync: Synchronizer, send: Any, recv: Any) -> None:
    """The reader process: open the log anew, synchronise, send windows, then its counters."""
    import signal

    from evproc.io.reader import open_log

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent's terminate() ends it at once
    recv.close()  # so that the parent's death breaks our pipe

    def put(msg: tuple[str, Any]) -> None:
        try:
            send.send(msg)
        except (BrokenPipeError, EOFError, OSError):  # the parent is gone
            os._exit(0)
        except Exception as exc:  # noqa: BLE001 - an object that does not pickle
            send.send(("error", "builtins", "RuntimeError", f"reader process: cannot send {msg[0]}: {exc}", None))
            os._exit(1)

    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    root.addHandler(_SendHandler(put))
    try:
        with open_log(path, io_config) as L:
            last_depth_ns = None
            for w in sync.windows(L.iter_streams(kinds)):
                same = w.depth is not None and w.depth.t_ns == last_depth_ns
                last_depth_ns = w.depth.t_ns if w.depth is not None else None
                put(("window", dataclasses.replace(w, depth=None) if same else w, same))
            put(("end", L.stats, L.damage, sync.stats))
    except BaseException as exc:  # noqa: BLE001 - sent to the parent, raised there
        cls = type(exc)
        put(("error", cls.__module__, cls.__qualname__, getattr(exc, "message", str(exc)), getattr(exc, "path", None)))
    send.close()


def _error(module: str, name: str, text: str, path: str | None) -> BaseException:
    """The reader's exception, rebuilt here: evproc's own classes as they were, others as RuntimeError."""
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        cls = None
    if isinstance(cls, type) and issubclass(cls, EvprocError):
        return cls(text, path)
    return RuntimeError(f"reader process: {name}: {text}")


def read_ahead(L: Log, kinds: Iterable[str], sync: Synchronizer) -> Iterator[Window]:
    """`sync.windows(L.iter_streams(kinds))`, produced by a forked process that reads the log
    (`L.path`, `L.io_config`) on the other core. At the end, `L.stats`, `L.damage` and
    `sync.stats` hold the reader's counters, as if it had run here; its errors are raised here."""
    import multiprocessing
    from multiprocessing.connection import wait

    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    try:
        import fcntl

        fcntl.fcntl(send.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except OSError:  # above /proc/sys/fs/pipe-max-size: the default buffer
        pass
    proc = ctx.Process(target=_reader_main, args=(str(L.path), L.io_config, tuple(kinds), sync, send, recv),
                       name="evproc-reader", daemon=True)  # fmt: skip
    proc.start()
    send.close()  # only the reader writes: its death is EOF here

    depth = None  # the last window's depth frame

    def died() -> InputError:
        return InputError(f"the reader process ended unexpectedly (exit code {proc.exitcode})", L.path)

    try:
        while True:
            wait([recv, proc.sentinel])
            if not recv.poll():  # the reader is gone and nothing is left to read
                proc.join()
                raise died()
            try:
                msg = recv.recv()
            except (EOFError, OSError):  # OSError: "got end of file during message"
                proc.join()
                raise died() from None
            kind = msg[0]
            if kind == "window":
                w, same_depth = msg[1], msg[2]
                if same_depth:
                    w = dataclasses.replace(w, depth=depth)
                depth = w.depth
                yield w
            elif kind == "log":
                record = msg[1]
                logging.getLogger(record.name).handle(record)
            elif kind == "end":
                L.stats, L.damage, sync.stats = msg[1], msg[2], msg[3]
                return
            else:
                raise _error(*msg[1:])
    finally:
        recv.close()
        if proc.is_alive():
            proc.terminate()
        proc.join()
