"""Plain data types shared by every stage. Conventions: ../SPEC §1.

Times are int64 nanoseconds (`t_ns`). Pixels: x = column, y = row, origin top-left. Camera optical
frame C: x right, y down, z forward. `R_AB` maps vectors of frame B into frame A.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EVENT_DTYPES = {"t_ns": np.int64, "x": np.uint16, "y": np.uint16, "p": np.int8}


@dataclass(frozen=True, slots=True)
class Events:
    """Events as a structure of arrays, sorted by time. `p`: +1 brighter, -1 darker."""

    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    p: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def empty() -> Events:
        return Events(*(np.empty(0, dtype=d) for d in EVENT_DTYPES.values()))

    @staticmethod
    def concat(parts: list[Events]) -> Events:
        if not parts:
            return Events.empty()
        if len(parts) == 1:
            return parts[0]
        return Events(
            np.concatenate([e.t_ns for e in parts]),
            np.concatenate([e.x for e in parts]),
            np.concatenate([e.y for e in parts]),
            np.concatenate([e.p for e in parts]),
        )

    def select(self, index: np.ndarray | slice) -> Events:
        return Events(self.t_ns[index], self.x[index], self.y[index], self.p[index])


@dataclass(frozen=True, slots=True)
class Triggers:
    """External-trigger events on the log clock: `t_ns` int64, `id` channel uint16, `polarity` int8
    (+1 edge bit 1, Metavision's rising edge; -1 edge bit 0)."""

    t_ns: np.ndarray
    id: np.ndarray
    polarity: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def empty() -> Triggers:
        return Triggers(np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.int8))

    @staticmethod
    def concat(parts: list[Triggers]) -> Triggers:
        if not parts:
            return Triggers.empty()
        if len(parts) == 1:
            return parts[0]
        return Triggers(
            np.concatenate([t.t_ns for t in parts]),
            np.concatenate([t.id for t in parts]),
            np.concatenate([t.polarity for t in parts]),
        )


@dataclass(frozen=True, slots=True)
class EventChunk:
    """Events of one message with the message's metadata (size may be 0 where unknown).

    `triggers`: external-trigger events of the message (driver packet formats), else None.
    `kept`: positions in the message of `events` (events outside the sensor dropped, out-of-order
    ones stable-sorted), None when they are the message's events in its order; `message_events`:
    the message's event count then (its `EventLabels` are per message event).
    """

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    events: Events
    triggers: Triggers | None = None
    kept: np.ndarray | None = None
    message_events: int = 0


@dataclass(frozen=True, slots=True)
class EventsBatch:
    """Consecutive events messages of one topic as one item (`Log.iter_streams(..., batches=True)`):
    their events joined (`events`, sorted by time across the messages too, every event inside the
    sensor: nothing dropped or reordered), message i's being `events[offsets[i]:offsets[i + 1]]`,
    its header stamp `stamps_ns[i]` (increasing)."""

    stamps_ns: tuple[int, ...]
    offsets: tuple[int, ...]
    frame_id: str
    width: int
    height: int
    events: Events

    @property
    def stamp_ns(self) -> int:
        """The first message's header stamp."""
        return self.stamps_ns[0]

    def chunks(self) -> list[EventChunk]:
        """One `EventChunk` per message (views of `events`)."""
        ev, o = self.events, self.offsets
        return [EventChunk(s, self.frame_id, self.width, self.height, ev.select(slice(o[i], o[i + 1])))
                for i, s in enumerate(self.stamps_ns)]


@dataclass(frozen=True, slots=True)
class LabelsBatch:
    """Consecutive `EventLabels` messages as one item (`Log.iter_streams(..., batches=True)`):
    message i's labels `labels[offsets[i]:offsets[i + 1]]`, stamped `stamps_ns[i]`."""

    stamps_ns: tuple[int, ...]
    offsets: tuple[int, ...]
    labels: np.ndarray

    def items(self) -> list[EventLabels]:
        """One `EventLabels` per message (views of `labels`)."""
        o = self.offsets
        return [EventLabels(s, self.labels[o[i]:o[i + 1]]) for i, s in enumerate(self.stamps_ns)]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample in the IMU frame: `omega_imu` rad/s, `accel_imu` m/s² (+9.81 up at rest)."""

    t_ns: int
    frame_id: str
    omega_imu: np.ndarray
    accel_imu: np.ndarray


@dataclass(frozen=True, slots=True)
class ImuBatch:
    """Consecutive IMU samples of one topic and frame, as arrays: `t_ns` int64 (n,), `omega_imu`
    rad/s and `accel_imu` m/s² float64 (n, 3), IMU frame (`Log.iter_streams(..., batches=True)`)."""

    t_ns: np.ndarray
    frame_id: str
    omega_imu: np.ndarray
    accel_imu: np.ndarray

    def samples(self) -> list[ImuSample]:
        """One `ImuSample` per row (rows are views)."""
        f, w, a = self.frame_id, self.omega_imu, self.accel_imu
        return [ImuSample(t, f, w[i], a[i]) for i, t in enumerate(self.t_ns.tolist())]


class DepthFrame:
    """A depth image in metres (float32, NaN where invalid), in the depth camera's optical frame.
    Read-only, like the other types here.

    A frame decoded from an image may hold the image as it came (`from_millimetres`: 16UC1,
    0 = invalid; `from_metres`: 32FC1 in either byte order, not finite or <= 0 = invalid):
    `depth_m` is then computed on first use, and a pickled frame carries the image as it came
    (16UC1: half the bytes). Most frames are never used when nothing is detected.
    """

    __slots__ = ("_depth_m", "_image", "frame_id", "t_ns")
    t_ns: int
    frame_id: str

    def __init__(self, t_ns: int, frame_id: str, depth_m: np.ndarray) -> None:
        _set = object.__setattr__
        _set(self, "t_ns", t_ns)
        _set(self, "frame_id", frame_id)
        _set(self, "_depth_m", depth_m)
        _set(self, "_image", None)

    @classmethod
    def from_millimetres(cls, t_ns: int, frame_id: str, mm: np.ndarray) -> DepthFrame:
        """A frame of uint16 millimetres (H×W, 0 where invalid), converted to metres when used."""
        return cls._from_image(t_ns, frame_id, mm, "u")

    @classmethod
    def from_metres(cls, t_ns: int, frame_id: str, image: np.ndarray) -> DepthFrame:
        """A frame of float32 metres (H×W, any byte order; invalid where not finite or <= 0),
        made native with NaN where invalid when used. `image` is kept as it is (it may be a
        read-only view of the message)."""
        return cls._from_image(t_ns, frame_id, image, "f")

    @classmethod
    def _from_image(cls, t_ns: int, frame_id: str, image: np.ndarray, kind: str) -> DepthFrame:
        if image.ndim != 2 or image.dtype.kind != kind or image.dtype.itemsize != (2 if kind == "u" else 4):
            raise ValueError(f"depth image must be 2-D {'uint16' if kind == 'u' else 'float32'}, got {image.dtype} {image.shape}")
        frame = cls(t_ns, frame_id, None)  # type: ignore[arg-type]
        object.__setattr__(frame, "_image", image)
        return frame

    @property
    def shape(self) -> tuple[int, ...]:
        """(H, W), without converting the image."""
        return (self._image if self._image is not None else self._depth_m).shape

    @property
    def depth_m(self) -> np.ndarray:
        depth = self._depth_m
        if depth is None:  # (the image stays: a concurrent first use computes the same)
            image = self._image
            depth = image.astype(np.float32)  # a native copy
            if image.dtype.kind == "u":
                depth *= np.float32(1e-3)
                np.copyto(depth, np.float32(np.nan), where=image == 0)
            else:
                np.copyto(depth, np.float32(np.nan), where=~((depth > 0) & (depth < np.inf)))
            depth.flags.writeable = False  # shared by whoever uses the frame
            object.__setattr__(self, "_depth_m", depth)
        return depth

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"DepthFrame is read-only: cannot set {name}")

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        image = self._image
        if image is not None:
            return DepthFrame._from_image, (self.t_ns, self.frame_id, image, image.dtype.kind)
        return DepthFrame, (self.t_ns, self.frame_id, self._depth_m)

    def __repr__(self) -> str:
        return f"DepthFrame(t_ns={self.t_ns}, frame_id={self.frame_id!r}, shape={self.shape})"


@dataclass(frozen=True, slots=True)
class CameraModel:
    """Pinhole camera with plumb_bob (k1, k2, p1, p2, k3) distortion, from `sensor_msgs/CameraInfo`."""

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    distortion_model: str = "plumb_bob"
    frame_id: str = ""

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


@dataclass(frozen=True, slots=True)
class Transform:
    """Rigid transform `T_parent_child`: p_parent = R_parent_child @ p_child + t_parent_child."""

    parent: str
    child: str
    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True, slots=True)
class Odometry:
    """UAV pose and twist at `t_ns`: `R_world_body`, `p_world_m`; velocity in W, rate in B."""

    t_ns: int
    p_world_m: np.ndarray
    R_world_body: np.ndarray
    v_world_m_s: np.ndarray | None = None
    omega_body: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class OdometryBatch:
    """Consecutive `Odometry` samples of one topic as arrays: `t_ns` int64 (n,), `p_world_m`,
    `v_world_m_s` (W) and `omega_body` (B) float64 (n, 3), `R_world_body` (n, 3, 3)
    (`Log.iter_streams(..., batches=True)`)."""

    t_ns: np.ndarray
    p_world_m: np.ndarray
    R_world_body: np.ndarray
    v_world_m_s: np.ndarray
    omega_body: np.ndarray

    def samples(self) -> list[Odometry]:
        """One `Odometry` per row (rows are views)."""
        p, R, v, w = self.p_world_m, self.R_world_body, self.v_world_m_s, self.omega_body
        return [Odometry(t, p[i], R[i], v[i], w[i]) for i, t in enumerate(self.t_ns.tolist())]


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A ground-truth sphere: marker `id`, centre in W (m), radius (m), velocity in W (m/s) if known
    (interpolated between two ground-truth sets, `sync`)."""

    id: int
    centre_world_m: np.ndarray
    radius_m: float
    velocity_world_m_s: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class ObstacleSet:
    """All ground-truth obstacles at `t_ns` (one `MarkerArray`)."""

    t_ns: int
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)


@dataclass(frozen=True, slots=True)
class EventLabels:
    """Per-event labels of one events message: obstacle id, 0 static scene, 65535 noise."""

    t_ns: int
    labels: np.ndarray


@dataclass(frozen=True, slots=True)
class Segment:
    """A motion segment that starts at `t_ns`."""

    t_ns: int
    name: str


LABEL_STATIC = 0
LABEL_NOISE = 65535
LABEL_MISSING = 65534
"""Label of events whose `EventLabels` message never arrived (unknown: not scored; not an obstacle id)."""
