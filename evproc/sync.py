"""Windows and synchronisation (SPEC §3): cut the event stream into windows and attach to each the
IMU samples that cover it, the nearest depth frame, the pose at the window end and the segment.

Streaming: input is an iterator of `(kind, item)` in log-time order as produced by
`log.iter_streams(...)` (kinds `events`, `imu`, `depth`, `odometry`, `segments`, `obstacles`,
`event_labels`, and `imu_batch` / `odometry_batch` / `events_batch` / `event_labels_batch` from
`iter_streams(..., batches=True)`: a batch counts as its first sample's (or message's) time, its
later samples are buffered early; an events batch waits for the labels of all its messages, else,
when they are overdue, goes on message by message; others are ignored). Memory is bounded by the
event rate times (window length + lookahead), not by the log length.

Windows: by `Δt` (`window_ns`), tiling time from the first event, `[t0 + kΔt, t0 + (k+1)Δt)`,
`t_end_ns = t0 + (k+1)Δt`; empty windows inside the stream are emitted too (zero events). Or by `N`
events (`batch_events`), `t_start_ns`/`t_end_ns` = first/last event time. Both are independent of
message boundaries. The reference time of a window is `t_end_ns` (SPEC §4).
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evproc.config import CompensationConfig
from evproc.errors import UsageError
from evproc.geometry import slerp, so3_exp
from evproc.types import (
    LABEL_MISSING,
    DepthFrame,
    EventChunk,
    EventLabels,
    Events,
    EventsBatch,
    Obstacle,
    ObstacleSet,
    Odometry,
    Segment,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Window:
    """One window of events and the data synchronised to it (times in ns)."""

    index: int
    t_start_ns: int
    t_end_ns: int
    """Reference time t_ref of the window (SPEC §4)."""
    events: Events
    labels: np.ndarray | None
    """uint16 per event (obstacle id, 0 static, 65535 noise, `LABEL_MISSING`), None without labels."""
    imu_t_ns: np.ndarray
    """int64 (M,): up to `imu_history` samples before the window, all inside it, one after it."""
    omega_imu: np.ndarray
    """float64 (M, 3) gyro rates in the IMU frame, rad/s."""
    imu_frame_id: str | None
    imu_gap: bool
    """True when the IMU samples do not cover the window with spacing <= `imu_max_gap_ns`."""
    depth: DepthFrame | None
    """Depth frame nearest to `t_end_ns` within `depth_max_dt_ns`, else None."""
    odometry: Odometry | None
    """Pose/velocity interpolated at `t_end_ns` (position linear, rotation slerp); extrapolated
    from the nearest sample (within half `odometry_max_gap_ns`) at the ends; None without pose."""
    segment: str | None
    """Motion segment active at `t_end_ns` (last `Segment` at or before it)."""
    obstacles: ObstacleSet | None = None
    """Ground-truth obstacles at `t_end_ns`, interpolated between the sets around it
    (`Synchronizer._obstacles_at`)."""
    depth_odometry: Odometry | None = None
    """Pose/velocity at the depth frame's own time `depth.t_ns` (as `odometry`) when
    `SyncParams.depth_pose`, else None (also without depth or pose). The depth-motion cue compares
    depth frames through these poses."""
    from_reader: Any = None
    """What a pipeline had computed for this window in the reader process (its `reader_work`,
    `reader_process`); None where the window was read in this process."""


@dataclass
class SyncStats:
    """Counters of one synchronisation run."""

    windows: int = 0
    windows_without_depth: int = 0
    windows_with_imu_gap: int = 0
    windows_without_imu: int = 0
    windows_without_odometry: int = 0
    """Counted only when the stream carries odometry at all."""
    events: int = 0
    late_events: int = 0
    """Events older than the open window's start (out of order across messages), kept in it."""
    chunks_missing_labels: int = 0
    imu_samples_not_finite: int = 0
    """IMU samples with a NaN or infinite rate, dropped (a window missing them is an IMU gap)."""
    poses_not_finite: int = 0
    """Poses with a NaN or infinite position or rotation, dropped; a non-finite velocity is
    dropped from its pose (as if not given)."""
    imu_samples_out_of_order: int = 0
    """IMU samples stamped at or before the last one kept (a duplicate stamp, or one going back: a
    driver restart, header stamps from two clocks), dropped: the windows' sample searches and the
    compensation (mean10's last samples, integrate's interpolation) need increasing stamps; a
    window missing them is an IMU gap as for any hole. Also those of a jump ahead that was undone
    (`_StampOrder`: a glitch stamped beyond the allowed gap)."""
    poses_out_of_order: int = 0
    """Poses stamped at or before the last one kept, dropped (as IMU samples: the pose at a window
    end is interpolated between the poses around it in stamp order)."""
    depth_frames_duplicate: int = 0
    """Depth frames with the stamp of one already buffered, dropped. A frame logged late is kept,
    in its place by stamp."""
    depth_frames_far_ahead: int = 0
    """Depth frames stamped more than `DEPTH_MAX_AHEAD_NS` beyond the log's progress (events, IMU,
    poses), dropped: a glitch, or another clock than theirs (such frames match no window, and
    they stayed in the buffer, which then grew with the log)."""
    max_buffered_items: int = 0
    """Peak number of buffered items (event parts, IMU samples, frames, poses, pending windows)."""


@dataclass(frozen=True)
class SyncParams:
    """Synchronisation parameters (SPEC §3); exactly one of `window_ns`, `batch_events`."""

    window_ns: int | None = 10_000_000
    batch_events: int | None = None
    depth_max_dt_ns: int = 25_000_000
    imu_history: int = 10
    imu_max_gap_ns: int = 10_000_000
    odometry_max_gap_ns: int = 200_000_000
    lookahead_ns: int = 50_000_000
    """A window is released once the stream has passed its end by this much (depth lookahead,
    plus slack for message latency). Must be >= `depth_max_dt_ns`."""
    with_labels: bool = False
    """Pair each events message with its `EventLabels` message (same stamp)."""
    depth_pose: bool = False
    """Also interpolate the pose at each window's depth frame (`Window.depth_odometry`)."""

    def __post_init__(self) -> None:
        if (self.window_ns is None) == (self.batch_events is None):
            raise UsageError("give exactly one of window length and batch size")
        if self.window_ns is not None and self.window_ns <= 0:
            raise UsageError(f"window length must be > 0, got {self.window_ns} ns")
        if self.batch_events is not None and self.batch_events <= 0:
            raise UsageError(f"batch size must be > 0, got {self.batch_events}")
        if self.lookahead_ns < self.depth_max_dt_ns:
            raise UsageError("lookahead must be at least the depth tolerance")
        if self.imu_history < 0:
            raise UsageError("imu_history must be >= 0")

    @staticmethod
    def from_config(cfg: CompensationConfig, with_labels: bool = False, depth_pose: bool = False) -> SyncParams:
        """Parameters from the `compensation` config section (ms → ns)."""

        def ns(ms: float) -> int:
            return int(round(ms * 1e6))

        return SyncParams(
            window_ns=None if cfg.batch_events is not None else ns(cfg.window_ms),
            batch_events=cfg.batch_events,
            depth_max_dt_ns=ns(cfg.depth_max_dt_ms),
            imu_history=max(cfg.imu_mean_samples, 1),
            imu_max_gap_ns=ns(cfg.imu_max_gap_ms),
            odometry_max_gap_ns=ns(cfg.odometry_max_gap_ms),
            lookahead_ns=ns(cfg.lookahead_ms),
            with_labels=with_labels,
            depth_pose=depth_pose,
        )


@dataclass
class _Open:
    """A window whose events are being collected."""

    index: int
    t_start_ns: int
    t_end_ns: int | None  # None in batch mode until closed
    parts: list[Events] = field(default_factory=list)
    label_parts: list[np.ndarray] = field(default_factory=list)
    count: int = 0
    last_t_ns: int = 0


JUMP_CONFIRM_SAMPLES = 10
"""Samples (IMU or poses) after a jump ahead beyond the stream's allowed gap that confirm it (an
outage the stream came back from); until then a sample back in order with the one before the jump
takes the jump for a glitch (one stamp, or a short burst, far in the future) and undoes it."""

_KEEP, _DROP, _UNDO_JUMP = 0, 1, 2

_NEVER = -(2**62)
"""`Synchronizer._now` before any stamp has moved it."""

DEPTH_MAX_AHEAD_NS = 1_000_000_000
"""A depth frame stamped more than this beyond the log's progress is dropped (`SyncStats.
depth_frames_far_ahead`); depth frames logged up to this much before the events of their time
(a driver's latency) are kept."""


class _StampOrder:
    """Stamps of one stream (IMU samples or poses, ns) must increase: `step(t)` says whether to
    keep a sample (`_KEEP`), drop it (`_DROP`: at or before the last one kept), or keep it after
    undoing an unconfirmed jump (`_UNDO_JUMP`: remove the samples stamped at or after
    `jump_at_ns`, then keep it). `settled`: no unconfirmed jump, so the last stamp may count as
    the log's progress (a stamp far ahead must not release windows early)."""

    __slots__ = ("gap_ns", "jump_at_ns", "jump_from_ns", "last_ns", "since_jump")

    def __init__(self, gap_ns: int) -> None:
        self.gap_ns = gap_ns
        self.last_ns: int | None = None
        self.jump_from_ns: int | None = None  # the last stamp before an unconfirmed jump
        self.jump_at_ns = 0  # the jump's first stamp
        self.since_jump = 0

    @property
    def settled(self) -> bool:
        return self.jump_from_ns is None

    def in_order(self, t_ns: np.ndarray) -> bool:
        """A batch of stamps that `step` would all keep without a jump: increasing, from after the
        last one, each within the gap, with no jump pending."""
        if not t_ns.shape[0] or not self.settled:
            return False
        steps = np.diff(t_ns)
        if self.last_ns is not None:
            first = int(t_ns[0]) - self.last_ns
            if not 0 < first <= self.gap_ns:
                return False
        return bool((steps > 0).all() and (steps <= self.gap_ns).all())

    def step(self, t: int) -> int:
        last = self.last_ns
        if last is not None and t <= last:
            if self.jump_from_ns is not None and self.jump_from_ns < t < self.jump_at_ns:
                self.jump_from_ns, self.last_ns = None, t
                return _UNDO_JUMP
            return _DROP
        if self.jump_from_ns is not None:
            self.since_jump += 1
            if self.since_jump >= JUMP_CONFIRM_SAMPLES:
                self.jump_from_ns = None  # the stream went on from it: an outage, not a glitch
        elif last is not None and t - last > self.gap_ns:
            self.jump_from_ns, self.jump_at_ns, self.since_jump = last, t, 1
        self.last_ns = t
        return _KEEP


class _GyroBuffer:
    """Time-ordered gyro samples (ns, rad/s in the IMU frame) as two arrays, appended a sample or a
    batch at a time (single samples are gathered in lists and joined when the arrays are read)."""

    __slots__ = ("_pending_t", "_pending_w", "_t", "_w")

    def __init__(self) -> None:
        self._t = np.empty(0, np.int64)
        self._w = np.empty((0, 3), np.float64)
        self._pending_t: list[int] = []
        self._pending_w: list[np.ndarray] = []

    def __len__(self) -> int:
        return self._t.shape[0] + len(self._pending_t)

    def append(self, t_ns: int, omega: np.ndarray) -> None:
        self._pending_t.append(t_ns)
        self._pending_w.append(omega)

    def extend(self, t_ns: np.ndarray, omega: np.ndarray) -> None:
        self._join()
        self._t = np.concatenate((self._t, t_ns))
        self._w = np.concatenate((self._w, omega))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_ns int64 (n,), omega float64 (n, 3)); read-only use (they are the buffer's)."""
        self._join()
        return self._t, self._w

    def drop_from(self, t_ns: int) -> int:
        """Remove the samples stamped at or after `t_ns` (the buffer is in stamp order); → how many."""
        self._join()
        k = int(np.searchsorted(self._t, t_ns, side="left"))
        n = self._t.shape[0] - k
        self._t, self._w = self._t[:k], self._w[:k]
        return n

    def drop_first(self, n: int) -> None:
        if n:
            self._join()
            self._t, self._w = self._t[n:], self._w[n:]

    def _join(self) -> None:
        if self._pending_t:
            self._t = np.concatenate((self._t, np.array(self._pending_t, np.int64)))
            self._w = np.concatenate((self._w, np.array(self._pending_w, np.float64).reshape(-1, 3)))
            self._pending_t.clear()
            self._pending_w.clear()


def _around(items: Iterable[Any], t: int) -> tuple[Any, Any]:
    """(last item at or before `t`, first after it) of time-ordered items with `t_ns`; None where
    there is none."""
    before = None
    for item in items:
        if item.t_ns <= t:
            before = item
        else:
            return before, item
    return before, None


def interpolate_odometry(a: Odometry, b: Odometry, t_ns: int) -> Odometry:
    """Pose at `t_ns` between `a` and `b`: position and velocities linear, rotation slerp. Poses
    without a velocity (`geometry_msgs/PoseStamped`) get the finite difference between them (m/s,
    W): the adaptive threshold's speed term and the collision test need it (they took 0 before)."""
    span = b.t_ns - a.t_ns
    s = 0.0 if span <= 0 else (t_ns - a.t_ns) / span

    def lerp(u: np.ndarray | None, v: np.ndarray | None) -> np.ndarray | None:
        if u is None or v is None:
            return u if v is None else (v if u is None else None)
        return (1.0 - s) * np.asarray(u, float) + s * np.asarray(v, float)

    v = lerp(a.v_world_m_s, b.v_world_m_s)
    if v is None and span > 0:
        v = (np.asarray(b.p_world_m, float) - np.asarray(a.p_world_m, float)) * (1e9 / span)
    return Odometry(
        t_ns=int(t_ns),
        p_world_m=lerp(a.p_world_m, b.p_world_m),
        R_world_body=slerp(np.asarray(a.R_world_body, float), np.asarray(b.R_world_body, float), s),
        v_world_m_s=v,
        omega_body=lerp(a.omega_body, b.omega_body),
    )


def extrapolate_odometry(o: Odometry, t_ns: int) -> Odometry:
    """Pose at `t_ns` from one sample, moved with its own velocity and body rate when known."""
    dt_s = (t_ns - o.t_ns) * 1e-9
    p = np.asarray(o.p_world_m, float)
    R = np.asarray(o.R_world_body, float)
    if o.v_world_m_s is not None:
        p = p + np.asarray(o.v_world_m_s, float) * dt_s
    if o.omega_body is not None:
        R = R @ so3_exp(np.asarray(o.omega_body, float) * dt_s)
    return Odometry(int(t_ns), p, R, o.v_world_m_s, o.omega_body)


class Synchronizer:
    """Turns a time-ordered `(kind, item)` stream into `Window`s; counters in `.stats`."""

    def __init__(self, params: SyncParams) -> None:
        self.p = params
        self.stats = SyncStats()

    # ------------------------------------------------------------------ public

    def windows(self, stream: Iterable[tuple[str, object]]) -> Iterator[Window]:
        self._reset()
        since_prune = 0
        for kind, item in stream:
            self._accept(kind, item)
            since_prune += 1
            if self._due():  # checked here: a generator call per item costs more than the test
                yield from self._release(final=False)
                since_prune = 64  # what the windows left need has moved on
            # pruned after each release and every 64 items (a stretch of the log without windows)
            if since_prune >= 64:
                self._prune()
                self._track_buffer()
                since_prune = 0
        self._flush_labels(force=True)
        self._close_open()
        yield from self._release(final=True)

    # ------------------------------------------------------------------ state

    def _reset(self) -> None:
        self.stats = SyncStats()
        self._now = _NEVER
        self._t0: int | None = None
        self._next_index = 0
        self._open: _Open | None = None
        self._pending: deque[_Open] = deque()
        self._imu = _GyroBuffer()
        self._imu_order = _StampOrder(self.p.imu_max_gap_ns)
        self._imu_frame: str | None = None
        self._depth: deque[DepthFrame] = deque()
        self._odom: deque[Odometry] = deque()
        self._odom_order = _StampOrder(self.p.odometry_max_gap_ns)
        self._seen_odometry = False
        self._segments: deque[Segment] = deque()
        self._obstacles: deque[ObstacleSet] = deque()
        self._unlabelled: deque[EventChunk | EventsBatch] = deque()
        self._labels: dict[int, EventLabels] = {}
        self._last_label_stamp = -(2**62)

    def _buffered(self) -> int:
        n = len(self._imu) + len(self._depth) + len(self._odom) + len(self._segments)
        n += len(self._obstacles) + len(self._unlabelled) + len(self._labels) + len(self._pending)
        n += sum(len(w.parts) for w in self._pending)
        if self._open is not None:
            n += len(self._open.parts)
        return n

    def _track_buffer(self) -> None:
        self.stats.max_buffered_items = max(self.stats.max_buffered_items, self._buffered())

    # ------------------------------------------------------------------ input

    def _accept(self, kind: str, item: Any) -> None:
        if kind == "events":
            ev = item.events
            t_item = int(ev.t_ns[-1]) if len(ev) else int(item.stamp_ns)
            self._now = max(self._now, t_item)
            if self.p.with_labels:
                self._unlabelled.append(item)
                self._flush_labels(force=False)
            else:
                self._add_events(ev, None)
        elif kind == "event_labels":
            self._labels[int(item.t_ns)] = item
            self._last_label_stamp = max(self._last_label_stamp, int(item.t_ns))
            self._flush_labels(force=False)
        elif kind == "events_batch":  # as its first message (the others' events are added early)
            o = item.offsets
            self._now = max(self._now, int(item.events.t_ns[o[1] - 1]) if o[1] else item.stamp_ns)
            if self.p.with_labels:
                self._unlabelled.append(item)
                self._flush_labels(force=False)
            else:
                self._add_events(item.events, None)
        elif kind == "event_labels_batch":
            for lab in item.items():
                self._labels[lab.t_ns] = lab
            self._last_label_stamp = max(self._last_label_stamp, item.stamps_ns[0])
            self._flush_labels(force=False)
        elif kind == "imu":  # moves `_now` where kept and settled (`_add_imu`)
            self._imu_frame = item.frame_id
            omega = np.asarray(item.omega_imu, dtype=np.float64).reshape(3)
            if not np.isfinite(omega).all():
                self.stats.imu_samples_not_finite += 1
            else:
                self._add_imu(int(item.t_ns), omega)
        elif kind == "imu_batch":  # at its first sample's place in the log: `_add_imu_batch` moves `_now`
            self._imu_frame = item.frame_id
            t_imu, omega = item.t_ns, np.asarray(item.omega_imu, dtype=np.float64)
            finite = np.isfinite(omega).all(axis=1)
            if not finite.all():
                self.stats.imu_samples_not_finite += int(np.count_nonzero(~finite))
                t_imu, omega = t_imu[finite], omega[finite]
            self._add_imu_batch(t_imu, omega)
        elif kind == "odometry_batch":  # as the IMU batch
            self._seen_odometry = True
            finite = all(bool(np.isfinite(a).all()) for a in (item.p_world_m, item.R_world_body,
                                                               item.v_world_m_s, item.omega_body))
            if finite and self._odom_order.in_order(item.t_ns):  # the usual case: all at once
                self._odom.extend(item.samples())
                self._odom_order.last_ns = int(item.t_ns[-1])
                self._now = max(self._now, int(item.t_ns[0]))
            else:
                self._add_poses(self._finite_poses(item.samples()))
        elif kind == "depth":
            self._add_depth(item)
        elif kind == "odometry":
            self._seen_odometry = True
            self._add_poses(self._finite_poses([item]))
        elif kind == "segments":
            self._segments.append(item)
        elif kind == "obstacles":
            self._obstacles.append(item)

    def _flush_labels(self, force: bool) -> None:
        """Move events chunks whose labels arrived (or will never arrive) into the windows."""
        while self._unlabelled:
            chunk = self._unlabelled[0]
            stamp = int(chunk.stamp_ns)
            if isinstance(chunk, EventsBatch):
                if not self._flush_batch(chunk, force):
                    return
                continue
            lab = self._labels.pop(stamp, None)
            if lab is None and not (force or self._overdue(stamp)):
                return
            self._unlabelled.popleft()
            n = len(chunk.events)
            n_message = n if chunk.kept is None else chunk.message_events
            if lab is not None and lab.labels.shape[0] == n_message:
                labels = np.asarray(lab.labels, dtype=np.uint16)
                if chunk.kept is not None:  # the events the reader kept, in its order
                    labels = labels[chunk.kept]
            else:
                self.stats.chunks_missing_labels += 1
                log.debug("events message stamped %d ns: no matching labels message", stamp)
                labels = np.full(n, LABEL_MISSING, dtype=np.uint16)
            self._add_events(chunk.events, labels)
            self._drop_labels_before(stamp)

    def _overdue(self, stamp: int) -> bool:
        """Whether the labels of the events message stamped `stamp` can no longer come: a later
        labels message came, or the log is `lookahead_ns` past it."""
        return self._last_label_stamp > stamp or self._now > stamp + self.p.lookahead_ns

    def _drop_labels_before(self, stamp: int) -> None:
        """Labels stamped before `stamp` can no longer match an events message (stamps increase)."""
        for old in [k for k in self._labels if k < stamp]:
            del self._labels[old]

    def _flush_batch(self, batch: EventsBatch, force: bool) -> bool:
        """`_flush_labels` of the events batch at the head of `_unlabelled`: its events with the
        labels of all its messages when they are in (each message's count); else, when the first
        message's are overdue or some message's do not fit, its messages in its place, one by
        one. False: it waits."""
        stamps, o = batch.stamps_ns, batch.offsets
        labs = [self._labels.get(s) for s in stamps]
        if all(lab is not None and lab.labels.shape[0] == o[i + 1] - o[i] for i, lab in enumerate(labs)):
            self._unlabelled.popleft()
            for s in stamps:
                self._labels.pop(s, None)  # (stamps increase: each once)
            labels = np.concatenate([lab.labels for lab in labs]).astype(np.uint16, copy=False)  # type: ignore[union-attr]
            self._add_events(batch.events, labels)
            self._drop_labels_before(stamps[-1])  # as after each of its messages
            return True
        complete = all(lab is not None for lab in labs)
        if not (force or complete or self._overdue(stamps[0])):
            return False
        self._unlabelled.popleft()
        self._unlabelled.extendleft(reversed(batch.chunks()))
        return True

    def _add_events(self, ev: Events, labels: np.ndarray | None) -> None:
        n = len(ev)
        if n == 0:
            return
        self.stats.events += n
        if self._t0 is None:
            self._t0 = int(ev.t_ns[0])
        if self.p.window_ns is not None:
            self._add_by_time(ev, labels)
        else:
            self._add_by_count(ev, labels)

    def _new_open(self, t_start_ns: int, t_end_ns: int | None) -> _Open:
        w = _Open(index=self._next_index, t_start_ns=t_start_ns, t_end_ns=t_end_ns, last_t_ns=t_start_ns)
        self._next_index += 1
        return w

    def _put(self, w: _Open, ev: Events, labels: np.ndarray | None) -> None:
        w.parts.append(ev)
        if labels is not None:
            w.label_parts.append(labels)
        w.count += len(ev)
        w.last_t_ns = max(w.last_t_ns, int(ev.t_ns[-1]))

    def _add_by_time(self, ev: Events, labels: np.ndarray | None) -> None:
        dt = self.p.window_ns
        assert dt is not None and self._t0 is not None
        t = ev.t_ns
        i = 0
        n = len(ev)
        while i < n:
            if self._open is None:
                k = max(0, (int(t[i]) - self._t0) // dt)
                start = self._t0 + k * dt
                self._open = self._new_open(start, start + dt)
            w = self._open
            assert w.t_end_ns is not None
            j = int(np.searchsorted(t, w.t_end_ns, side="left"))
            if j > i:
                if int(t[i]) < w.t_start_ns:  # (sorted: none is before the window when the first is not)
                    self.stats.late_events += int(np.count_nonzero(t[i:j] < w.t_start_ns))
                self._put(w, ev.select(slice(i, j)), None if labels is None else labels[i:j])
                i = j
            if i < n:  # the next event is at or beyond this window's end: close it, open the next
                self._pending.append(w)
                self._open = self._new_open(w.t_end_ns, w.t_end_ns + dt)

    def _add_by_count(self, ev: Events, labels: np.ndarray | None) -> None:
        cap = self.p.batch_events
        assert cap is not None
        i = 0
        n = len(ev)
        while i < n:
            if self._open is None:
                self._open = self._new_open(int(ev.t_ns[i]), None)
            w = self._open
            take = min(cap - w.count, n - i)
            self._put(w, ev.select(slice(i, i + take)), None if labels is None else labels[i : i + take])
            i += take
            if w.count >= cap:
                w.t_end_ns = w.last_t_ns
                self._pending.append(w)
                self._open = None

    def _close_open(self) -> None:
        w = self._open
        self._open = None
        if w is None or w.count == 0:
            return
        if w.t_end_ns is None:
            w.t_end_ns = w.last_t_ns
        self._pending.append(w)

    # ------------------------------------------------------------------ output

    def _due(self) -> bool:
        """The oldest closed window can be built: the log has passed its end by the lookahead
        (with `depth_pose`, plus the depth tolerance: the pose is interpolated at a depth frame up
        to that much after the window's end, so the odometry after it must be in)."""
        wait = self.p.lookahead_ns + (self.p.depth_max_dt_ns if self.p.depth_pose else 0)
        return bool(self._pending) and self._now > self._pending[0].t_end_ns + wait  # type: ignore[operator]

    def _release(self, final: bool) -> Iterator[Window]:
        while self._pending and (final or self._due()):
            yield self._build(self._pending.popleft(), final)

    def _build(self, w: _Open, final: bool = False) -> Window:
        assert w.t_end_ns is not None
        t_end = w.t_end_ns
        events = Events.concat(w.parts) if w.parts else Events.empty()
        labels = None
        if self.p.with_labels:
            labels = np.concatenate(w.label_parts) if w.label_parts else np.empty(0, np.uint16)
        # the log's last window may end after its data: the IMU must cover it up to its last event
        # (up to its end, the whole window was an IMU gap, and its events were dropped)
        cover_end = min(t_end, int(events.t_ns[-1])) if final and len(events) else t_end
        imu_t, omega, gap = self._imu_for(w.t_start_ns, t_end, cover_end)
        depth = self._depth_for(t_end)
        odom = self._odometry_for(t_end)
        depth_odom = None
        if self.p.depth_pose and depth is not None:
            depth_odom = odom if depth.t_ns == t_end else self._odometry_for(int(depth.t_ns))
        active, _ = _around(self._segments, t_end)
        segment = active.name if active is not None else None
        obstacles = self._obstacles_at(t_end)
        st = self.stats
        st.windows += 1
        st.windows_without_depth += depth is None
        st.windows_with_imu_gap += gap
        st.windows_without_imu += imu_t.shape[0] == 0
        st.windows_without_odometry += self._seen_odometry and odom is None
        return Window(
            index=w.index,
            t_start_ns=w.t_start_ns,
            t_end_ns=t_end,
            events=events,
            labels=labels,
            imu_t_ns=imu_t,
            omega_imu=omega,
            imu_frame_id=self._imu_frame,
            imu_gap=gap,
            depth=depth,
            odometry=odom,
            segment=segment,
            obstacles=obstacles,
            depth_odometry=depth_odom,
        )

    def _obstacles_at(self, t: int) -> ObstacleSet | None:
        """Ground-truth obstacles at `t`: linear between the sets just before (or at) and after it,
        each obstacle in both with its velocity from the two (SPEC §5: "at the same time"); the
        latest set at or before `t` as it is when no later one is buffered; None before the first."""
        before, after = _around(self._obstacles, t)
        if before is None or after is None:
            return before
        dt_ns = after.t_ns - before.t_ns
        a = (t - before.t_ns) / dt_ns
        later = {o.id: o for o in after.obstacles}
        out = []
        for o in before.obstacles:
            n = later.get(o.id)
            if n is None:
                out.append(o)
                continue
            c0, c1 = np.asarray(o.centre_world_m, float), np.asarray(n.centre_world_m, float)
            out.append(Obstacle(o.id, c0 + a * (c1 - c0), o.radius_m, (c1 - c0) * (1e9 / dt_ns)))
        return ObstacleSet(t_ns=t, obstacles=tuple(out))

    def _imu_for(self, t_start: int, t_end: int, cover_end: int | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """The window's gyro samples (with `imu_history` before it) and whether they leave a gap:
        they must cover it from `t_start` to `cover_end` (default `t_end`)."""
        if not len(self._imu):
            return np.empty(0, np.int64), np.empty((0, 3)), True
        cover_end = t_end if cover_end is None else cover_end
        t, omega_all = self._imu.arrays()
        lo, last = t.searchsorted((t_start, cover_end), side="left").tolist()
        first, hi = t.searchsorted((t_start, t_end), side="right").tolist()
        first -= 1
        a = max(0, lo - self.p.imu_history)
        b = min(t.shape[0], hi + 1)
        omega = omega_all[a:b].copy()
        # covered: samples from the last one <= t_start (first) to the first one >= cover_end
        # (last), spaced <= the gap limit, with the first/last within the gap limit of the ends
        gap_ns = self.p.imu_max_gap_ns
        seg = t[max(first, 0) : min(last, t.shape[0] - 1) + 1]
        gap = (
            seg.shape[0] == 0
            or abs(int(seg[0]) - t_start) > gap_ns
            or abs(cover_end - int(seg[-1])) > gap_ns
            or (seg.shape[0] > 1 and int(np.diff(seg).max()) > gap_ns)
        )
        return t[a:b].copy(), omega, bool(gap)

    def _depth_for(self, t_end: int) -> DepthFrame | None:
        best = None
        best_dt = self.p.depth_max_dt_ns + 1
        for d in self._depth:
            dt = abs(int(d.t_ns) - t_end)
            if dt < best_dt:
                best, best_dt = d, dt
        return best

    def _finite_poses(self, poses: Iterable[Odometry]) -> list[Odometry]:
        """`poses` without those whose position or rotation is not finite, and without a velocity
        or body rate that is not (`stats.poses_not_finite`)."""
        out = []
        for o in poses:
            if not (np.isfinite(o.p_world_m).all() and np.isfinite(o.R_world_body).all()):
                self.stats.poses_not_finite += 1
                continue
            if o.v_world_m_s is not None and not np.isfinite(o.v_world_m_s).all():
                o = dataclasses.replace(o, v_world_m_s=None)
            if o.omega_body is not None and not np.isfinite(o.omega_body).all():
                o = dataclasses.replace(o, omega_body=None)
            out.append(o)
        return out

    def _add_imu(self, t: int, omega: np.ndarray, move_now: bool = True) -> int:
        """One finite IMU sample through `_imu_order` (dropped ones counted in
        `stats.imu_samples_out_of_order`, an undone jump's too); a kept one moves `_now` when the
        order is settled (and `move_now`). → `_imu_order.step`'s action."""
        action = self._imu_order.step(t)
        if action == _DROP:
            self.stats.imu_samples_out_of_order += 1
            return action
        if action == _UNDO_JUMP:
            self.stats.imu_samples_out_of_order += self._imu.drop_from(self._imu_order.jump_at_ns)
        self._imu.append(t, omega)
        if move_now and self._imu_order.settled:
            self._now = max(self._now, t)
        return action

    def _add_imu_batch(self, t_ns: np.ndarray, omega: np.ndarray) -> None:
        """A batch's finite IMU samples (in log order): all at once when `_imu_order.in_order`
        (the usual case), else one by one (`_add_imu`). `_now` moves to its first kept sample:
        the batch is at that sample's place in the log."""
        if not t_ns.shape[0]:
            return
        if self._imu_order.in_order(t_ns):
            self._imu.extend(t_ns, omega)
            self._imu_order.last_ns = int(t_ns[-1])
            self._now = max(self._now, int(t_ns[0]))
            return
        kept: list[int] = []
        for t, w in zip(t_ns.tolist(), omega):
            action = self._add_imu(int(t), w, move_now=False)
            if action == _UNDO_JUMP:
                kept = [k for k in kept if k < self._imu_order.jump_at_ns]
            if action != _DROP:
                kept.append(int(t))
        if kept and self._imu_order.settled:
            self._now = max(self._now, kept[0])

    def _add_depth(self, frame: DepthFrame) -> None:
        """A depth frame into the buffer, kept in stamp order (`stats.depth_frames_duplicate`,
        `depth_frames_far_ahead`). Depth stamps do not move `_now`: one stamped far ahead released
        every pending window at once, and a camera's frame period (up to 170 ms at 6 Hz) is no
        allowed gap to judge its jumps by."""
        t = int(frame.t_ns)
        self._drop_depth_far_ahead()
        if self._now != _NEVER and t > self._now + DEPTH_MAX_AHEAD_NS:
            self.stats.depth_frames_far_ahead += 1
            return
        buf = self._depth
        if buf and t <= int(buf[-1].t_ns):  # logged late: into its place; a duplicate stamp: dropped
            stamps = [int(d.t_ns) for d in buf]
            k = bisect.bisect_left(stamps, t)
            if k < len(stamps) and stamps[k] == t:
                self.stats.depth_frames_duplicate += 1
                return
            buf.insert(k, frame)
            return
        buf.append(frame)

    def _drop_depth_far_ahead(self) -> None:
        """Drop the buffered depth frames (the latest ones: the buffer is in stamp order) stamped
        more than `DEPTH_MAX_AHEAD_NS` beyond `_now`: those that came before the log's progress
        was known (a first frame stamped far ahead)."""
        if self._now == _NEVER:
            return
        limit = self._now + DEPTH_MAX_AHEAD_NS
        while self._depth and int(self._depth[-1].t_ns) > limit:
            self._depth.pop()
            self.stats.depth_frames_far_ahead += 1

    def _add_poses(self, poses: Iterable[Odometry]) -> None:
        """`poses` (in log order) into the buffer through `_odom_order`, as IMU samples
        (`_add_imu`; `stats.poses_out_of_order`); the first kept one moves `_now` when settled."""
        first: int | None = None
        for o in poses:
            t = int(o.t_ns)
            action = self._odom_order.step(t)
            if action == _DROP:
                self.stats.poses_out_of_order += 1
                continue
            if action == _UNDO_JUMP:
                while self._odom and int(self._odom[-1].t_ns) >= self._odom_order.jump_at_ns:
                    self._odom.pop()
                    self.stats.poses_out_of_order += 1
            self._odom.append(o)
            first = t if first is None else min(first, t)
        if first is not None and self._odom_order.settled:
            self._now = max(self._now, first)

    def _odometry_for(self, t_end: int) -> Odometry | None:
        prev, nxt = _around(self._odom, t_end)
        gap = self.p.odometry_max_gap_ns
        if prev is not None and nxt is not None and nxt.t_ns - prev.t_ns <= gap:
            return interpolate_odometry(prev, nxt, t_end)
        near = [o for o in (prev, nxt) if o is not None and abs(o.t_ns - t_end) <= gap / 2]
        if not near:
            return None
        o = min(near, key=lambda q: abs(q.t_ns - t_end))
        return extrapolate_odometry(o, t_end)

    # ------------------------------------------------------------------ memory

    def _earliest_needed(self) -> tuple[int, int] | None:
        """(earliest start, earliest end lower bound) over windows not yet released."""
        ws = list(self._pending)
        if self._open is not None:
            ws.append(self._open)
        if not ws:
            if self._unlabelled:
                t = int(self._unlabelled[0].stamp_ns)
                return t, t
            return None
        start = min(w.t_start_ns for w in ws)
        end = min(w.t_end_ns if w.t_end_ns is not None else w.last_t_ns for w in ws)
        if self._unlabelled:
            t = int(self._unlabelled[0].stamp_ns)
            start, end = min(start, t), min(end, t)
        return start, end

    def _prune(self) -> None:
        need = self._earliest_needed()
        if need is None:
            # nothing open: keep only what a future window could use (events come after `now`)
            start = end = self._now
        else:
            start, end = need
        h = self.p.imu_history
        t_imu, _ = self._imu.arrays()
        later = t_imu[h:] >= start  # drop from the front while the sample h on is before `start`
        self._imu.drop_first(int(later.argmax()) if later.any() else later.shape[0])
        self._drop_depth_far_ahead()
        while self._depth and self._depth[0].t_ns < end - self.p.depth_max_dt_ns:
            self._depth.popleft()
        # odometry: with `depth_pose` also back to the oldest depth frame a window may take
        odom_end = end - self.p.depth_max_dt_ns if self.p.depth_pose else end
        while len(self._odom) >= 2 and self._odom[1].t_ns <= odom_end:
            self._odom.popleft()
        for buf in (self._segments, self._obstacles):
            while len(buf) >= 2 and buf[1].t_ns <= end:
                buf.popleft()
