"""Reading a log in a second process: the synchronised windows of `pipeline.CompensationPipeline`
produced by a forked reader while this process computes (one core each).

Two ways to start it: `read_ahead` forks when the pipeline starts reading, and the reader reads
the parent's opened log through a handle of its own (`Log.reopen_in_child`: the metadata parsed
here is inherited); `EarlyReader` forks before the log is opened here (`cli.common.run_one`, MCAP
logs), and the reader opens the log and builds the same pipeline itself, ~0.1 s ahead of this
process, and first says what it reads (`("spec", streams, SyncParams)`), which the pipeline checks.

It sends over a one-way pipe `("window", state)` (`_window_state`: the window as a flat tuple of
plain values and packed arrays), `("log", LogRecord)` (its log records, re-emitted here through
this process's handlers, so captured or redirected logging sees them), and finally `("end",
ReadStats, damage, SyncStats)` or `("error", ...)`. The bulk arrays travel through shared memory
(`SharedSlots`, mapped before the fork): each window's events and labels (copied out and given
back on receipt), and each depth image once (two of five 10 ms windows share their 60 Hz frame),
copied out only when used (`_SharedDepthFrame`), which without the depth cue is a few frames in a
hundred. The semaphores of the slots and the pipe's buffer (`PIPE_BYTES`) bound how far ahead the
reader gets, so memory stays bounded. A message is one frame (`_frame`): pickle protocol 5, the
buffers of `OOB_MIN_BYTES` or more out of band, written with one `writev` and read with two reads
into one aligned buffer. (Pickling in a sender thread fed by a queue cost 0.45 s more CPU per 10 s
of log than pickling in line: GIL hand-overs.) Either side's death is seen by the other: here
through the process sentinel and EOF on the pipe (an `InputError`, never a hang), there through
a broken pipe or, waiting for a slot, a new parent process id (it exits).
Used only where forking is safe: Linux, a process without other threads, not a daemon (a Dask
worker); elsewhere the caller reads in-process.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import importlib
import logging
import math
import os
import pickle
import signal
import struct
import sys
import threading
import weakref
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np

from evproc.errors import EvprocError, InputError
from evproc.types import DepthFrame, Events, Obstacle, ObstacleSet, Odometry

if TYPE_CHECKING:
    from evproc.io.reader import Log
    from evproc.sync import Synchronizer, Window

logger = logging.getLogger(__name__)

PIPE_BYTES = 1 << 20
"""Kernel buffer of the pipe (Linux `F_SETPIPE_SZ`; the default 64 kB when refused): the reader
process may be this far ahead of the computing one, about four 10 ms windows with depth."""
DEPTH_SLOTS = 16
"""Depth images the reader may have put in shared memory ahead of this process (`SharedSlots`)."""
EVENT_SLOTS = 16
"""Windows whose events and labels the reader may have put in shared memory ahead of this process."""
EARLY_DEPTH_SLOT_BYTES = 1 << 21
"""Bytes of a depth slot of an `EarlyReader`, sized before the log is open (640×480 float32 fits;
larger frames go through the pipe); only the pages used take memory."""
EVENT_SLOT_BYTES = 1 << 19
"""Bytes of events and labels in one slot (35 000 events with labels); larger windows go through the pipe."""
OOB_MIN_BYTES = 4096
"""Arrays at least this large travel out of band (smaller ones inside the pickle)."""
_LENGTH = struct.Struct("<Q")  # bytes of the frame after this
_ALIGN = 16  # every part starts at a multiple of this in the frame (arrays live in it aligned)
_PAD = bytes(_ALIGN)


def _padded(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _frame(msg: object) -> list[bytes | memoryview]:
    """`msg` as one frame: its length (u64), then the part count (u64) and sizes (u64), the
    pickle and its out-of-band buffers, each part padded to `_ALIGN` bytes."""
    bufs: list[memoryview] = []

    def out_of_band(b: pickle.PickleBuffer) -> bool:
        try:
            m = b.raw()
        except BufferError:  # not contiguous: in band
            return True
        if m.nbytes < OOB_MIN_BYTES:
            return True
        bufs.append(m)
        return False

    head = pickle.dumps(msg, protocol=5, buffer_callback=out_of_band)
    sizes = [len(head), *(m.nbytes for m in bufs)]
    table = struct.pack(f"<{len(sizes) + 1}Q", len(sizes), *sizes)
    parts: list[bytes | memoryview] = []
    length = 0
    for part in (table, head, *bufs):
        n = len(part) if isinstance(part, bytes) else part.nbytes
        parts.append(part)
        if n % _ALIGN:
            parts.append(_PAD[: _ALIGN - n % _ALIGN])
        length += _padded(n)
    return [_LENGTH.pack(length), *parts]


def _write_all(fd: int, parts: list[bytes | memoryview]) -> None:
    """Write every part (one `writev` while the pipe takes it all)."""
    views = [memoryview(p).cast("B") for p in parts]
    while views:
        n = os.writev(fd, views[:1024])  # IOV_MAX
        while views and n >= views[0].nbytes:
            n -= views[0].nbytes
            views.pop(0)
        if n:
            views[0] = views[0][n:]


def _read(fd: int, n: int) -> memoryview:
    """The next `n` bytes of the pipe, in a buffer of their own (the arrays received into it keep
    it alive; malloc aligns it; not zeroed first, unlike a bytearray); EOFError when the writer
    is gone first."""
    buf = memoryview(np.empty(n, dtype=np.uint8))
    got = 0
    while got < n:
        k = os.readv(fd, [buf[got:]])
        if k == 0:
            raise EOFError
        got += k
    return buf


def _receive(fd: int) -> Any:
    """One frame of `_frame` → the message, read with two reads into one buffer (the message's
    arrays are views of it); EOFError when the writer died before or within it."""
    (length,) = _LENGTH.unpack(_read(fd, _LENGTH.size))
    frame = _read(fd, length)
    (count,) = struct.unpack_from("<Q", frame)
    sizes = struct.unpack_from(f"<{count}Q", frame, 8)
    pos = _padded(8 * (count + 1))
    parts = []
    for n in sizes:
        parts.append(frame[pos : pos + n])
        pos += _padded(n)
    return pickle.loads(parts[0], buffers=parts[1:])


def _packed(a: np.ndarray | None) -> Any:
    """An array as (dtype, shape, `PickleBuffer`): a fifth of the pickling and a third of the
    unpickling of the array itself (numpy's reduce is Python-level work per array, ~17 per
    window); out of band from `OOB_MIN_BYTES` like any buffer. Not C-contiguous: the array."""
    if a is None or not a.flags.c_contiguous:
        return a
    return a.dtype.str, a.shape, pickle.PickleBuffer(a)


def _unpacked(p: Any) -> np.ndarray | None:
    if p is None or isinstance(p, np.ndarray):
        return p
    dtype, shape, buf = p
    return np.frombuffer(buf, dtype=dtype).reshape(shape)  # writable: the buffer is the receiver's


def _odometry_state(o: Odometry | None) -> tuple[Any, ...] | None:
    if o is None:
        return None
    return o.t_ns, _packed(o.p_world_m), _packed(o.R_world_body), _packed(o.v_world_m_s), _packed(o.omega_body)


def _odometry_from_state(s: tuple[Any, ...] | None) -> Odometry | None:
    return None if s is None else Odometry(s[0], *(_unpacked(a) for a in s[1:]))


Spec = tuple[str, tuple[int, ...], int]
"""Where an array lies in a slot: (dtype, shape, byte offset after the slot's head)."""


class SharedSlots:
    """Shared memory for the bulk arrays the reader sends: a ring of `n` slots (a seq u64, then
    the arrays, 16-byte aligned) mapped before the fork, so the arrays travel as a slot number
    instead of through the pipe (two kernel copies become two memory copies). The reader takes a
    slot per message (`free`, a semaphore: it waits while all are taken, so it is at most `n`
    messages ahead); this process gives them back in the order they were taken, so the ring
    order is the slot order. Arrays that do not fit a slot go through the pipe."""

    HEAD = 64

    def __init__(self, ctx: Any, n: int, payload_bytes: int, what: str) -> None:
        import mmap

        self.n, self.payload_bytes, self.what = n, payload_bytes, what
        self.slot_bytes = self.HEAD + _padded(payload_bytes)
        self.mem = mmap.mmap(-1, n * self.slot_bytes)  # anonymous and shared: the child sees it
        self.free = ctx.Semaphore(n)
        self.seq = 0  # the reader's count of messages put (each process has its own copy)
        self.parent = os.getpid()

    def put(self, arrays: list[np.ndarray]) -> tuple[int, int, tuple[Spec, ...]] | None:
        """(Reader.) Copy `arrays` into the next slot → (slot, seq, specs); None if they do not fit."""
        specs, at = [], 0
        for a in arrays:
            if not a.flags.c_contiguous:
                return None
            specs.append((a.dtype.str, a.shape, at))
            at += _padded(a.nbytes)
        if at > self.payload_bytes:
            return None
        while not self.free.acquire(timeout=1.0):
            if os.getppid() != self.parent:  # the computing process is gone: nobody gives slots back
                os._exit(0)
        slot, seq = self.seq % self.n, self.seq
        self.seq += 1
        base = slot * self.slot_bytes
        struct.pack_into("<Q", self.mem, base, seq)
        for a, (_d, _s, off) in zip(arrays, specs, strict=True):
            if a.nbytes:
                np.frombuffer(self.mem, np.uint8, a.nbytes, base + self.HEAD + off)[:] = a.reshape(-1).view(np.uint8)
        return slot, seq, tuple(specs)

    def get(self, slot: int, seq: int, specs: tuple[Spec, ...]) -> list[np.ndarray]:
        """(Here.) Copies of message `seq`'s arrays from `slot`; `RuntimeError` if the slot already
        holds a later message (it was given back before it was read: a bug)."""
        base = slot * self.slot_bytes + self.HEAD
        out = []
        for dtype, shape, off in specs:
            a = np.frombuffer(self.mem, dtype, math.prod(shape), base + off)
            out.append((a if len(shape) == 1 else a.reshape(shape)).copy())
        if struct.unpack_from("<Q", self.mem, base - self.HEAD)[0] != seq:
            raise RuntimeError(f"{self.what} {seq} was overwritten in its shared slot before it was read")
        return out


class _SharedDepthFrame(DepthFrame):  # type: ignore[misc, valid-type]
    """A depth frame whose image is in a `SharedSlots` slot: copied out on first use (a few frames
    in a hundred without the depth cue: those of windows with detections). `read_ahead` gives
    the slot back two frames later, after copying out a frame someone still holds."""

    __slots__ = ("__weakref__", "_load", "_shape")

    @property
    def shape(self) -> tuple[int, ...]:
        return self._shape

    def materialize(self) -> None:
        """Copy the image out of its slot (before the slot is given back, for a frame still held)."""
        if self._depth_m is None and self._image is None:
            object.__setattr__(self, "_image", self._load())

    @property
    def depth_m(self) -> np.ndarray:
        self.materialize()
        return DepthFrame.depth_m.fget(self)  # type: ignore[attr-defined]

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        self.materialize()  # the frame travels as an ordinary one
        return DepthFrame.__reduce__(self)


def _depth_state(d: DepthFrame | None, slots: SharedSlots | None = None) -> tuple[Any, ...] | None:
    if d is None:
        return None
    image = d._image  # as it came (converted where it is used), else the metres
    if image is not None and slots is not None:
        at = slots.put([image])
        if at is not None:
            return d.t_ns, d.frame_id, "slot", at
    return d.t_ns, d.frame_id, image is not None, _packed(image if image is not None else d.depth_m)


def _depth_from_state(s: tuple[Any, ...] | None, slots: SharedSlots | None = None) -> DepthFrame | None:
    if s is None:
        return None
    t_ns, frame_id, kind = s[0], s[1], s[2]
    if kind == "slot":
        if slots is None:
            raise RuntimeError("reader process: a depth frame in a shared slot, but no slots here")
        slot, seq, specs = s[3]
        frame = _SharedDepthFrame(t_ns, frame_id, None)
        object.__setattr__(frame, "_load", lambda: slots.get(slot, seq, specs)[0])
        object.__setattr__(frame, "_shape", tuple(specs[0][1]))
        return frame
    array = _unpacked(s[3])
    if not kind:
        return DepthFrame(t_ns, frame_id, array)
    return DepthFrame._from_image(t_ns, frame_id, array, array.dtype.kind)


@dataclasses.dataclass(frozen=True)
class Shared:
    """The shared slots of one reader process: `events` for each window's events and labels, `depth`
    for the depth images (None where not used)."""

    events: SharedSlots | None
    depth: SharedSlots | None

    @staticmethod
    def create(ctx: Any, depth_image_bytes: int | None) -> Shared:
        """Mapped here, before the fork; depth slots of `depth_image_bytes` each (None: no depth)."""
        if DEPTH_SLOTS < 3:  # two frames stay given out (`_windows`) while the reader fills a third
            raise ValueError(f"DEPTH_SLOTS must be at least 3, got {DEPTH_SLOTS}")
        depth = None if depth_image_bytes is None else SharedSlots(ctx, DEPTH_SLOTS, depth_image_bytes, "depth frame")
        return Shared(SharedSlots(ctx, EVENT_SLOTS, EVENT_SLOT_BYTES, "window"), depth)


def _window_state(w: Window, same_depth: bool, shared: Shared | None = None, from_reader: Any = None) -> tuple[Any, ...]:
    """`w` as a flat tuple of plain values and packed arrays (`_window_from_state` undoes it):
    unpickling it costs a fraction of unpickling the dataclasses, whose `__setstate__` is Python
    code. The events and labels are in a shared slot when they fit one; the depth frame is `True`
    when `same_depth` (the receiver has it from the window before); `from_reader` becomes the
    received window's `from_reader`."""
    ev, obs = w.events, w.obstacles
    bulk = [ev.t_ns, ev.x, ev.y, ev.p] if w.labels is None else [ev.t_ns, ev.x, ev.y, ev.p, w.labels]
    at = shared.events.put(bulk) if shared is not None and shared.events is not None else None
    return (w.index, w.t_start_ns, w.t_end_ns, ("slot", at) if at is not None else tuple(_packed(a) for a in bulk),
            _packed(w.imu_t_ns), _packed(w.omega_imu), w.imu_frame_id, w.imu_gap,
            True if same_depth else _depth_state(w.depth, shared.depth if shared is not None else None),
            _odometry_state(w.odometry), w.segment,
            None if obs is None else (obs.t_ns, tuple((q.id, _packed(q.centre_world_m), q.radius_m,
                                                       _packed(q.velocity_world_m_s)) for q in obs.obstacles)),
            _odometry_state(w.depth_odometry), from_reader)


def _window_from_state(s: tuple[Any, ...], depth: DepthFrame | None, shared: Shared | None = None) -> Window:
    """The `Window` of `_window_state` (`depth`: the frame to use when it was not sent); a slot of
    events is copied out and given back at once."""
    from evproc.sync import Window

    if s[3][0] == "slot":
        if shared is None or shared.events is None:
            raise RuntimeError("reader process: events in a shared slot, but no slots here")
        bulk = shared.events.get(*s[3][1])
        shared.events.free.release()
    else:
        bulk = [_unpacked(a) for a in s[3]]
    obs = s[11]
    return Window(
        index=s[0], t_start_ns=s[1], t_end_ns=s[2], events=Events(*bulk[:4]),
        labels=bulk[4] if len(bulk) > 4 else None, imu_t_ns=_unpacked(s[4]), omega_imu=_unpacked(s[5]),
        imu_frame_id=s[6], imu_gap=s[7],
        depth=depth if s[8] is True else _depth_from_state(s[8], shared.depth if shared is not None else None),
        odometry=_odometry_from_state(s[9]), segment=s[10],
        obstacles=None if obs is None else ObstacleSet(
            obs[0], tuple(Obstacle(q[0], _unpacked(q[1]), q[2], _unpacked(q[3])) for q in obs[1])),
        depth_odometry=_odometry_from_state(s[12]),
        from_reader=s[13],
    )


def can_fork() -> bool:
    """Fork only where it is safe: Linux, no other threads in this process, not a daemon process."""
    import multiprocessing

    return (sys.platform.startswith("linux") and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)  # fmt: skip


class _SendHandler(logging.Handler):
    """The reader's log records, formatted and sent."""

    def __init__(self, send: Callable[[tuple[Any, ...]], None]) -> None:
        super().__init__()
        self.send = send
        self.muted = False
        """Drop records (while the log is opened again: the parent logged the same ones)."""

    def emit(self, record: logging.LogRecord) -> None:
        if self.muted:
            return
        record.msg, record.args = record.getMessage(), None  # picklable whatever the arguments
        record.exc_info = record.exc_text = None
        self.send(("log", record))


Work = Callable[["Window"], Any]
"""Work a pipeline does on each synchronised window in the reader process (`CompensationPipeline.
reader_work`); its result travels with the window (`Window.from_reader`)."""


def _reopened(L: Log, kinds: tuple[str, ...], sync: Synchronizer, work: Work | None
              ) -> tuple[Log, tuple[str, ...], Synchronizer, Work | None]:
    """(In the child of `read_ahead`.) The parent's opened log through a handle of its own."""
    L.reopen_in_child()  # the parent's metadata (streams, calibration, types) as it is
    return L, kinds, sync, work


def _opened(path: Any, io_config: Any, make_pipeline: Callable[[Log], Any]
            ) -> tuple[Log, tuple[str, ...], Synchronizer, Work | None]:
    """(In the child of `EarlyReader`.) The log opened here and the same pipeline built on it as
    the parent builds: its streams, synchroniser (the parent checks they are its own) and work."""
    from evproc.io.reader import open_log
    from evproc.pipeline import _reading

    L = open_log(path, io_config)
    comp = _reading(make_pipeline(L))
    return L, tuple(sorted(comp.setup.kinds)), comp.sync, comp.reader_work


def _reader_main(setup: Callable[[], tuple[Log, tuple[str, ...], Synchronizer, Work | None]], wfd: int,
                 rfd: int, shared: Shared | None = None, send_spec: bool = False) -> None:
    """The reader process: `setup()` (the log with a handle of its own, the streams to read, the
    synchroniser, the work on each window), then synchronise, send windows with the work's
    results, then its counters (first what it reads, with `send_spec`)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent's terminate() ends it at once
    child_signals()  # (blocked by `_start` until here)
    os.close(rfd)  # so that the parent's death breaks our pipe

    def put(msg: tuple[Any, ...]) -> None:
        try:
            parts = _frame(msg)
        except Exception as exc:  # noqa: BLE001 - an object that does not pickle
            parts = _frame(("error", "builtins", "RuntimeError", f"reader process: cannot send {msg[0]}: {exc}", None))
            with contextlib.suppress(OSError):  # the parent may be gone too
                _write_all(wfd, parts)
            os._exit(1)
        try:
            _write_all(wfd, parts)
        except OSError:  # the parent is gone (BrokenPipeError)
            os._exit(0)

    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = _SendHandler(put)
    root.addHandler(handler)
    try:
        handler.muted = True  # opening is deterministic: its warnings (damage) are the parent's too
        try:
            L, kinds, sync, work = setup()
        finally:
            handler.muted = False
        if send_spec:
            put(("spec", kinds, sync.p))
        with L:
            last_depth_ns = None
            for w in sync.windows(L.iter_streams(kinds, batches=True)):
                same = w.depth is not None and w.depth.t_ns == last_depth_ns
                last_depth_ns = w.depth.t_ns if w.depth is not None else None
                put(("window", _window_state(w, same, shared, None if work is None else work(w))))
            put(("end", L.stats, L.damage, sync.stats))
    except BaseException as exc:  # noqa: BLE001 - sent to the parent, raised there
        cls = type(exc)
        put(("error", cls.__module__, cls.__qualname__, getattr(exc, "message", str(exc)), getattr(exc, "path", None)))
    os.close(wfd)


def _error(module: str, name: str, text: str, path: str | None) -> BaseException:
    """The reader's exception, rebuilt here: evproc's own classes as they were, others as RuntimeError."""
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        cls = None
    if isinstance(cls, type) and issubclass(cls, EvprocError):
        return cls(text, path)
    return RuntimeError(f"reader process: {name}: {text}")


def _pipe() -> tuple[int, int]:
    rfd, wfd = os.pipe()
    try:
        import fcntl

        fcntl.fcntl(wfd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except OSError:  # above /proc/sys/fs/pipe-max-size: the default buffer
        pass
    return rfd, wfd


_FORK_BLOCKED = {signal.SIGINT, signal.SIGTERM}
"""Signals blocked across a fork (`start_blocked`): the child gets them only once it has set its own
handlers (`_reader_main`, the simulator's `_band_loop`). Before, a SIGTERM (`EarlyReader.close` right after the start) or Ctrl-C in the child's
first moments ran the parent's handlers in the child, which then went on in the parent's code (a
second copy of the command, or of a test run)."""


def start_blocked(proc: Any) -> None:
    """`proc.start()` (a fork) with `_FORK_BLOCKED` blocked, this thread's mask restored after: the
    child must call `child_signals()` once it has set its own handlers."""
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _FORK_BLOCKED)
    try:
        proc.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)


def child_signals() -> None:
    """In a child forked by `start_blocked`: let its `_FORK_BLOCKED` signals in (its handlers set)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _FORK_BLOCKED)


def _start(ctx: Any, args: tuple[Any, ...], rfd: int, wfd: int) -> Any:
    """Fork the reader process (`_reader_main(*args)`), the write end then closed here."""
    proc = ctx.Process(target=_reader_main, args=args, name="evproc-reader", daemon=True)
    try:
        start_blocked(proc)
    except BaseException:
        os.close(rfd)
        raise
    finally:
        os.close(wfd)  # only the reader writes: its death is EOF here
    return proc


def read_ahead(L: Log, kinds: Iterable[str], sync: Synchronizer, work: Work | None = None) -> Iterator[Window]:
    """`sync.windows(L.iter_streams(kinds))`, produced by a forked process that reads the log
    (`L.path`, `L.io_config`) on the other core, each window with `work(window)` done there as its
    `from_reader`. At the end, `L.stats`, `L.damage` and `sync.stats` hold the reader's counters,
    as if it had run here; its errors are raised here."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    kinds = tuple(kinds)
    cam = L.depth_camera
    shared = Shared.create(ctx, 4 * cam.width * cam.height if "depth" in kinds and cam is not None else None)
    rfd, wfd = _pipe()
    proc = _start(ctx, (functools.partial(_reopened, L, kinds, sync, work), wfd, rfd, shared), rfd, wfd)
    return _windows(proc, rfd, shared, L, sync, None)


class EarlyReader:
    """A reader process started before this process opens the log: it opens the log itself and
    builds the same pipeline on it (`make_pipeline`), so that its first windows are ready when
    this process has opened the log and built its pipeline (~0.1 s later). Give it to the
    pipeline (`CompensationPipeline.early_reader`), which checks the streams and synchroniser
    it reads with are its own (else reads as `read_ahead`); `close()` in any case."""

    def __init__(self, path: Any, io_config: Any, make_pipeline: Callable[[Log], Any]) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        self.shared = Shared.create(ctx, EARLY_DEPTH_SLOT_BYTES)  # (the log's depth size is not known yet)
        self.rfd, wfd = _pipe()
        self.proc = _start(ctx, (functools.partial(_opened, path, io_config, make_pipeline), wfd, self.rfd,
                                 self.shared, True), self.rfd, wfd)
        self.taken = False

    def windows(self, L: Log, kinds: Iterable[str], sync: Synchronizer, work: Work | None = None) -> Iterator[Window]:
        """As `read_ahead(L, kinds, sync, work)`, from this reader (once; its work is that of the
        pipeline it built, `work` that of a `read_ahead` in its place)."""
        if self.taken:
            raise RuntimeError("EarlyReader.windows: already taken")
        self.taken = True
        return _windows(self.proc, self.rfd, self.shared, L, sync, tuple(sorted(kinds)), work)

    def close(self) -> None:
        """End the reader if its windows were never taken (an error before reading)."""
        if not self.taken:
            self.taken = True
            os.close(self.rfd)
            if self.proc.is_alive():
                self.proc.terminate()
            self.proc.join()


def _windows(proc: Any, rfd: int, shared: Shared, L: Log, sync: Synchronizer,
             spec: tuple[str, ...] | None, work: Work | None = None) -> Iterator[Window]:
    """The windows the reader process `proc` sends on `rfd` (first its `spec`, which must be
    `spec` and `sync`'s parameters, else it is ended and the log read as `read_ahead`)."""
    import select

    poller = select.poll()  # one poll per message: the pipe, or the reader's end
    poller.register(rfd, select.POLLIN)
    poller.register(proc.sentinel, select.POLLIN)
    depth = None  # the last window's depth frame
    given: collections.deque[weakref.ref[_SharedDepthFrame]] = collections.deque()  # frames in slots, oldest first
    slots = shared.depth

    def died() -> InputError:
        return InputError(f"the reader process ended unexpectedly (exit code {proc.exitcode})", L.path)

    try:
        while True:
            ready = {fd for fd, _event in poller.poll()}
            if rfd not in ready:  # the reader is gone and nothing is left to read
                proc.join()
                raise died()
            try:
                msg = _receive(rfd)
            except (EOFError, OSError):  # the reader ended before or within a message
                proc.join()
                raise died() from None
            kind = msg[0]
            if kind == "window":
                w = _window_from_state(msg[1], depth, shared)
                if isinstance(w.depth, _SharedDepthFrame) and w.depth is not depth:
                    given.append(weakref.ref(w.depth))
                    # give back the slots of all but the last two frames (the consumer's loop may
                    # still hold the window before); a frame still alive is copied out first
                    while len(given) > 2:
                        old = given.popleft()()
                        if old is not None:
                            old.materialize()
                        slots.free.release()  # type: ignore[union-attr]
                depth = w.depth
                yield w
            elif kind == "spec":
                if (msg[1], msg[2]) != (spec, sync.p):  # not what this pipeline reads: read it alone
                    logger.debug("early reader read %s with %s, not %s with %s", msg[1], msg[2], spec, sync.p)
                    proc.terminate()
                    yield from read_ahead(L, spec or (), sync, work)
                    return
            elif kind == "log":
                record = msg[1]
                logging.getLogger(record.name).handle(record)
            elif kind == "end":
                L.stats, L.damage, sync.stats = msg[1], msg[2], msg[3]
                return
            else:
                raise _error(*msg[1:])
    finally:
        os.close(rfd)
        if proc.is_alive():
            proc.terminate()
        proc.join()  # (the slots stay mapped while a frame of theirs is alive)
