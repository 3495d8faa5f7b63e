"""The reader process's frames (`reader_process._frame` / `_receive`) over a real pipe."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from evproc import reader_process as rp
from evproc.types import DepthFrame, Events


def _through_pipe(msgs: list[object]) -> list[object]:
    """Send `msgs` from a thread through a pipe with the default (64 kB) buffer, receive them here."""
    rfd, wfd = os.pipe()

    def writer() -> None:
        for m in msgs:
            rp._write_all(wfd, rp._frame(m))
        os.close(wfd)

    t = threading.Thread(target=writer)
    t.start()
    try:
        out = [rp._receive(rfd) for _ in msgs]
        with pytest.raises(EOFError):  # the writer closed its end: EOF, not a hang
            rp._receive(rfd)
    finally:
        t.join()
        os.close(rfd)
    return out


def _buffer_bytes(a: np.ndarray) -> int:
    """Size of the memory block that array `a` keeps alive."""
    base: object = a
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    if isinstance(base, memoryview):
        base = base.obj
    return len(base) if isinstance(base, (bytes, bytearray)) else base.nbytes  # type: ignore[union-attr]


def test_frames_round_trip_large_small_and_strided_arrays():
    rng = np.random.default_rng(0)
    n = 50_000  # 400 kB of times: larger than the pipe buffer, so writev is partial
    ev = Events(np.sort(rng.integers(0, 10**9, n)), rng.integers(0, 240, n).astype(np.uint16),
                rng.integers(0, 180, n).astype(np.uint16), rng.choice(np.array([-1, 1], np.int8), n))
    depth = DepthFrame(5, "depth", rng.uniform(0.3, 9.0, (180, 240)).astype(np.float32))
    small = np.arange(3.0)
    strided = np.arange(40_000, dtype=np.float64)[::3]  # not contiguous: pickled in band
    fortran = np.asfortranarray(rng.normal(size=(300, 40)))
    msgs = [("window", ev, depth, small, strided, fortran), ("log", "text"), ("end", None, {"k": [1, 2]})]
    got = _through_pipe(msgs)
    assert got[1:] == msgs[1:]
    g_ev, g_depth, g_small, g_strided, g_fortran = got[0][1:]
    for name in ("t_ns", "x", "y", "p"):
        a, b = getattr(g_ev, name), getattr(ev, name)
        assert a.dtype == b.dtype and np.array_equal(a, b)
        assert a.ctypes.data % 16 == 0  # each array aligned in the frame's (malloc-aligned) buffer
    assert (g_depth.t_ns, g_depth.frame_id) == (5, "depth") and np.array_equal(g_depth.depth_m, depth.depth_m)
    assert g_depth.depth_m.dtype == np.float32 and g_depth.depth_m.flags.writeable
    np.testing.assert_array_equal(g_small, small)
    np.testing.assert_array_equal(g_strided, strided)
    np.testing.assert_array_equal(g_fortran, fortran)
    g_ev.t_ns[0] = -1  # received arrays are the receiver's own (writable)
    # a kept array pins its own message's buffer, nothing else
    (length,) = rp._LENGTH.unpack(rp._frame(msgs[0])[0])
    assert _buffer_bytes(g_depth.depth_m) == length
    raw = DepthFrame.from_metres(6, "d", depth.depth_m)  # a frame as a log gives it: metres made when used
    g_raw = _through_pipe([raw])[0]
    assert _buffer_bytes(g_raw.depth_m) == depth.depth_m.nbytes and np.array_equal(g_raw.depth_m, depth.depth_m)


def test_large_arrays_travel_out_of_band():
    big = np.zeros(rp.OOB_MIN_BYTES // 8 + 1)
    parts = rp._frame(("window", big, np.zeros(4)))
    (length,) = rp._LENGTH.unpack(parts[0])
    assert length == sum(memoryview(p).nbytes for p in parts[1:]) and length % 16 == 0
    (count,) = np.frombuffer(bytes(parts[1])[:8], "<u8")
    assert count == 2  # the pickle and the one large array; the small one is inside the pickle
    assert any(isinstance(p, memoryview) and p.nbytes == big.nbytes for p in parts)


def test_a_frame_cut_short_is_eof():
    rfd, wfd = os.pipe()
    data = b"".join(bytes(p) for p in rp._frame(("window", np.arange(10_000.0))))
    os.write(wfd, data[: len(data) // 3])
    os.close(wfd)
    try:
        with pytest.raises(EOFError):
            rp._receive(rfd)
    finally:
        os.close(rfd)


def test_windows_travel_flat_and_come_back_equal():
    """`_window_state` / `_window_from_state` over a pipe: every field back as it was, with and
    without depth, pose, obstacles and labels; a shared depth frame is not sent again."""
    from evproc.sync import Window
    from evproc.types import Obstacle, ObstacleSet, Odometry

    rng = np.random.default_rng(3)
    n = 3000
    ev = Events(np.sort(rng.integers(0, 10**7, n)), rng.integers(0, 240, n).astype(np.uint16),
                rng.integers(0, 180, n).astype(np.uint16), rng.choice(np.array([-1, 1], np.int8), n))
    depth = DepthFrame.from_metres(9, "depth", rng.uniform(0.3, 9.0, (180, 240)).astype(np.float32))
    odo = Odometry(7, rng.normal(size=3), np.eye(3), rng.normal(size=3), None)
    obs = ObstacleSet(8, (Obstacle(3, rng.normal(size=3), 0.2, rng.normal(size=3)), Obstacle(4, rng.normal(size=3), 0.1)))
    full = Window(0, 0, 10**7, ev, rng.integers(0, 3, n).astype(np.uint16), np.arange(5) * 10**6,
                  rng.normal(size=(5, 3)), "imu", False, depth, odo, "forward", obs, odo)
    bare = Window(1, 10**7, 2 * 10**7, Events.empty(), None, np.empty(0, np.int64), np.empty((0, 3)), None, True,
                  None, None, None)
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    shared = rp.Shared(rp.SharedSlots(ctx, 4, 64 * 1024, "window"), rp.SharedSlots(ctx, 3, 4 * 240 * 180, "depth frame"))
    cases = [(full, False), (full, True), (bare, False)]
    for slots in (None, shared):
        sent = [("window", rp._window_state(w, same, slots)) for w, same in cases]
        assert sent[1][1][8] is True  # not the frame again
        assert (sent[0][1][3][0] == "slot") == (slots is not None)  # the events in a slot
        got, depth_before = [], None
        for msg in _through_pipe(sent):
            w = rp._window_from_state(msg[1], depth_before, slots)
            depth_before = w.depth
            got.append(w)
        _windows_equal(got, [w for w, _ in cases])


def _windows_equal(got, want):
    from evproc.sync import Window
    from evproc.types import ObstacleSet, Odometry

    for a, b in zip(got, want, strict=True):
        for name in Window.__dataclass_fields__:
            u, v = getattr(a, name), getattr(b, name)
            if name == "events":
                for f in ("t_ns", "x", "y", "p"):
                    assert np.array_equal(getattr(u, f), getattr(v, f)) and getattr(u, f).dtype == getattr(v, f).dtype
            elif name == "depth":
                assert (u is None) == (v is None) and (u is None or np.array_equal(u.depth_m, v.depth_m, equal_nan=True))
            elif isinstance(v, np.ndarray):
                assert u.dtype == v.dtype and np.array_equal(u, v), name
            elif isinstance(v, (Odometry, ObstacleSet)):
                assert repr(u) == repr(v), name
            else:
                assert u == v, name
    assert got[1].depth is got[0].depth


def test_shared_slots_round_trip_and_refuse_what_does_not_fit():
    import multiprocessing
    import pickle

    ctx = multiprocessing.get_context("fork")
    slots = rp.SharedSlots(ctx, 3, 4 * 6 * 4 + 16, "depth frame")
    rng = np.random.default_rng(4)
    metres = rng.uniform(0.3, 9, (4, 6)).astype(">f4")  # any byte order travels as it is
    mm = rng.integers(0, 9000, (4, 6)).astype(np.uint16)
    a, b = slots.put([metres]), slots.put([mm, np.arange(3, dtype=np.int8)])
    assert a[:2] == (0, 0) and b[:2] == (1, 1)
    (got,) = slots.get(*a)
    assert got.dtype == metres.dtype and np.array_equal(got, metres)
    got_mm, got_small = slots.get(*b)
    assert np.array_equal(got_mm, mm) and np.array_equal(got_small, [0, 1, 2]) and got_small.dtype == np.int8
    assert slots.put([np.zeros((5, 6), np.float32)]) is None  # larger than a slot: sent in the pipe
    assert slots.put([np.zeros((4, 12), np.float32)[:, ::2]]) is None  # not contiguous
    slots.free.release()
    slots.free.release()  # (as read_ahead gives them back)
    slots.put([mm])
    slots.put([mm])  # message 3 is in slot 0 now
    with pytest.raises(RuntimeError, match="overwritten"):
        slots.get(*a)
    depth = rp.SharedSlots(ctx, 3, 4 * 6 * 4, "depth frame")
    frame = rp._depth_from_state(rp._depth_state(DepthFrame.from_millimetres(5, "d", mm), depth), depth)
    assert isinstance(frame, rp._SharedDepthFrame) and frame.shape == (4, 6) and frame._image is None
    again = pickle.loads(pickle.dumps(frame))  # copied out: an ordinary frame
    assert type(again) is DepthFrame and np.array_equal(again.depth_m, frame.depth_m)


@pytest.mark.skipif(not rp.can_fork(), reason="the reader process forks")
def test_the_reader_gets_sigterm_and_sigint_only_once_its_own_handlers_are_set(monkeypatch):
    """`_start` forks with SIGTERM and SIGINT blocked (and unblocks them here after): a signal in
    the child's first moments (an `EarlyReader` closed at once) waits for `_reader_main`'s own
    handlers instead of running this process's handlers in the child, which then went on in
    this process's code. The child sees both blocked at its start."""
    import multiprocessing
    import signal

    def report_mask(_setup, wfd, rfd, *_rest):
        os.close(rfd)
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
        os.write(wfd, b"".join(b"T" if s == signal.SIGTERM else b"I" if s == signal.SIGINT else b"" for s in blocked))
        os._exit(0)

    monkeypatch.setattr(rp, "_reader_main", report_mask)
    before = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    rfd, wfd = rp._pipe()
    proc = rp._start(multiprocessing.get_context("fork"), (None, wfd, rfd), rfd, wfd)
    proc.join(30)
    got = os.read(rfd, 16)
    os.close(rfd)
    assert sorted(got.decode()) == ["I", "T"]
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == before  # this process's mask as it was
