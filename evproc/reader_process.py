"""Reading a log in a second process: the synchronised windows of `pipeline.CompensationPipeline`
produced by a forked reader while this process computes (one core each).

The reader opens the log anew and sends, over a one-way pipe: `("window", Window)`, `("log",
LogRecord)` (its log records, re-emitted here through this process's handlers, so captured or
redirected logging sees them), and finally `("end", ReadStats, damage, SyncStats)` or `("error",
...)`. A sender thread in the reader keeps up to `READ_AHEAD_WINDOWS` windows queued, so memory stays
bounded. Either side's death is seen by the other: here through the process sentinel and EOF on
the pipe (an `InputError`, never a hang), there through a broken pipe (it exits).
Used only where forking is safe: Linux, a process without other threads, not a daemon (a Dask
worker); elsewhere the caller reads in-process.
"""

from __future__ import annotations

import importlib
import logging
import os
import queue
import sys
import threading
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, Any

from evproc.errors import EvprocError, InputError

if TYPE_CHECKING:
    from evproc.io.reader import Log
    from evproc.sync import Synchronizer, Window

READ_AHEAD_WINDOWS = 16
"""Windows the reader process may be ahead of the computing one (bounds the memory)."""


def can_fork() -> bool:
    """Fork only where it is safe: Linux, no other threads in this process, not a daemon process."""
    import multiprocessing

    return (sys.platform.startswith("linux") and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)  # fmt: skip


class _SendHandler(logging.Handler):
    """The reader's log records, formatted and handed to the sender."""

    def __init__(self, out: queue.Queue[tuple[str, Any]]) -> None:
        super().__init__()
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        record.msg, record.args = record.getMessage(), None  # picklable whatever the arguments
        record.exc_info = record.exc_text = None
        self.out.put(("log", record))


def _reader_main(path: str, io_config: Any, kinds: tuple[str, ...], sync: Synchronizer, send: Any, recv: Any) -> None:
    """The reader process: open the log anew, synchronise, send windows, then its counters."""
    import signal

    from evproc.io.reader import open_log

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent's terminate() ends it at once
    recv.close()  # so that the parent's death breaks our pipe
    out: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=READ_AHEAD_WINDOWS)

    def sender() -> None:
        while True:
            msg = out.get()
            try:
                send.send(msg)
            except (BrokenPipeError, EOFError, OSError):  # the parent is gone
                os._exit(0)
            except Exception as exc:  # noqa: BLE001 - an object that does not pickle
                send.send(("error", "builtins", "RuntimeError", f"reader process: cannot send {msg[0]}: {exc}", None))
                os._exit(1)
            if msg[0] in ("end", "error"):
                return

    thread = threading.Thread(target=sender, name="evproc-reader-send", daemon=True)
    thread.start()
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    root.addHandler(_SendHandler(out))
    try:
        with open_log(path, io_config) as L:
            for w in sync.windows(L.iter_streams(kinds)):
                out.put(("window", w))
            out.put(("end", L.stats, L.damage, sync.stats))
    except BaseException as exc:  # noqa: BLE001 - sent to the parent, raised there
        cls = type(exc)
        out.put(("error", cls.__module__, cls.__qualname__, getattr(exc, "message", str(exc)), getattr(exc, "path", None)))
    thread.join()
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
    proc = ctx.Process(target=_reader_main, args=(str(L.path), L.io_config, tuple(kinds), sync, send, recv),
                       name="evproc-reader", daemon=True)  # fmt: skip
    proc.start()
    send.close()  # only the reader writes: its death is EOF here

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
                yield msg[1]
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
