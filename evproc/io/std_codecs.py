"""Struct codecs for the high-rate standard messages: `sensor_msgs/Imu`, `nav_msgs/Odometry`,
`sensor_msgs/Image` (depth) and `visualization_msgs/MarkerArray` (ground-truth obstacles).

A generic deserialiser spends ~50 µs on one of these (1 kHz IMU + 1 kHz odometry: a second per
10 s of log); their layouts are fixed, so they are read here with one `struct.unpack_from` each.
Used only when the log's definitions of every type involved equal the reference store's
(`layout_is_standard`); results equal `messages.imu_from_msg` / `odometry_from_msg` on the generic
decode (tests/io/test_std_codecs.py). Layouts, after the `Header` (see `event_codecs`):
- Imu: orientation (4 f8), covariance (9 f8), angular_velocity (3 f8), covariance (9 f8),
  linear_acceleration (3 f8), covariance (9 f8): 37 float64.
- Odometry: child_frame_id (string), pose (position 3 f8, orientation 4 f8), covariance (36 f8),
  twist (linear 3 f8, angular 3 f8), covariance (36 f8): 85 float64.
In CDR the float64 block is 8-aligned relative to the payload; in ROS 1 it is packed.
- Image: height, width (u32), encoding (string), is_bigendian (u8), step (u32, 4-aligned in CDR),
  data (u32 length + bytes): read as a view of the message, without the generic decoder's copy.
- MarkerArray: a u32 count of `Marker`s, each read field by field (`_Cursor`, CDR alignment
  rules) up to the pose and scale that `ObstacleSet` needs, the rest skipped: ROS 1 (Noetic) ends
  with points, colors, text, mesh_resource, mesh_use_embedded_materials; ROS 2 (Humble) has
  texture_resource, texture (`CompressedImage`), uv_coordinates after colors and mesh_file before
  the last bool.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from evproc.geometry import quat_rows
from evproc.io.event_codecs import (
    NS,
    _cdr_align,
    _check_size,
    _need,
    _string,
    cdr_endian,
    parse_header_cdr,
    parse_header_ros1,
)
from evproc.io.messages import camera_model, depth_from_image, obstacle_set, transform
from evproc.io.typestore import same_definitions
from evproc.types import CameraModel, DepthFrame, ImuBatch, ImuSample, ObstacleSet, Odometry, OdometryBatch, Segment, Transform

IMU_TYPE = "sensor_msgs/msg/Imu"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
IMAGE_TYPE = "sensor_msgs/msg/Image"
MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"
STRING_TYPE = "std_msgs/msg/String"
# every type whose layout the codecs assume, per fast type
LAYOUT_TYPES = {
    IMU_TYPE: (IMU_TYPE, "std_msgs/msg/Header", "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Vector3"),
    ODOMETRY_TYPE: (ODOMETRY_TYPE, "std_msgs/msg/Header", "geometry_msgs/msg/PoseWithCovariance",
                    "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
                    "geometry_msgs/msg/TwistWithCovariance", "geometry_msgs/msg/Twist",
                    "geometry_msgs/msg/Vector3"),
    IMAGE_TYPE: (IMAGE_TYPE, "std_msgs/msg/Header"),
    MARKER_ARRAY_TYPE: (MARKER_ARRAY_TYPE, "visualization_msgs/msg/Marker", "std_msgs/msg/Header",
                        "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
                        "geometry_msgs/msg/Vector3", "std_msgs/msg/ColorRGBA", "builtin_interfaces/msg/Duration",
                        "sensor_msgs/msg/CompressedImage", "visualization_msgs/msg/UVCoordinate",
                        "visualization_msgs/msg/MeshFile"),
    CAMERA_INFO_TYPE: (CAMERA_INFO_TYPE, "std_msgs/msg/Header", "sensor_msgs/msg/RegionOfInterest"),
    TF_TYPE: (TF_TYPE, "geometry_msgs/msg/TransformStamped", "std_msgs/msg/Header", "geometry_msgs/msg/Transform",
              "geometry_msgs/msg/Vector3", "geometry_msgs/msg/Quaternion"),
    STRING_TYPE: (STRING_TYPE,),
}  # fmt: skip
"""Types a fast decoder assumes. Those the reference lacks (ROS 1 has no MeshFile) are not
compared: the compared type that would hold them is then defined without them."""
REFERENCE_TYPES = tuple(LAYOUT_TYPES)
"""The fast types, whose definitions (with their dependencies) are bundled as the reference
(`typestore.reference_types`)."""
_IMU = {e: struct.Struct(e + "37d") for e in "<>"}
_ODOM = {e: struct.Struct(e + "85d") for e in "<>"}


def layout_is_standard(store: Any, reference: Mapping[str, Any]) -> dict[str, bool]:
    """Per fast type: are the definitions in `store` (the log's: a type store or its field
    definitions) those of `reference` (field definitions of rosbags' store of the log's ROS
    version: `typestore.reference_types`)?"""
    ref, defs = reference, getattr(store, "fielddefs", store)
    return {msgtype: same_definitions(defs, ref, [n for n in names if n in ref])
            for msgtype, names in LAYOUT_TYPES.items()}


def _header(raw: memoryview | bytes, cdr: bool) -> tuple[str, int, str, int]:
    if cdr:
        return parse_header_cdr(raw)
    stamp_ns, frame_id, pos = parse_header_ros1(raw)
    return "<", stamp_ns, frame_id, pos


def _floats(raw: memoryview | bytes, pos: int, endian: str, cdr: bool, layout: dict[str, struct.Struct],
            what: str) -> tuple[float, ...]:  # fmt: skip
    if cdr:
        pos = _cdr_align(pos, 8)
    fmt = layout[endian]
    _check_size(raw, pos + fmt.size, cdr, what)
    return fmt.unpack_from(raw, pos)


def decode_imu(raw: memoryview | bytes, cdr: bool, t_ns: int = 0) -> ImuSample:  # noqa: ARG001
    """A serialised `sensor_msgs/Imu` (CDR or ROS 1) → `ImuSample` (IMU frame, rad/s, m/s²)."""
    endian, stamp_ns, frame_id, pos = _header(raw, cdr)
    f = _floats(raw, pos, endian, cdr, _IMU, "Imu fields")
    return ImuSample(stamp_ns, frame_id, np.array(f[13:16]), np.array(f[25:28]))


def decode_odometry(raw: memoryview | bytes, cdr: bool, t_ns: int = 0) -> Odometry:  # noqa: ARG001
    """A serialised `nav_msgs/Odometry` → `Odometry`: pose in W, twist in the child (body) frame as
    ROS has it, so `v_world = R_world_body · v_body` and `omega_body` is kept in B."""
    endian, stamp_ns, _frame_id, pos = _header(raw, cdr)
    _child, pos = _string(raw, _cdr_align(pos, 4) if cdr else pos, endian, cdr)
    f = _floats(raw, pos, endian, cdr, _ODOM, "Odometry fields")
    R = quat_rows(f[3], f[4], f[5], f[6])
    vx, vy, vz = f[43], f[44], f[45]
    v_world = [r[0] * vx + r[1] * vy + r[2] * vz for r in R]
    return Odometry(stamp_ns, np.array(f[0:3]), np.array(R), np.array(v_world), np.array(f[46:49]))


def _uniform_rows(raws: list[memoryview | bytes], fixed: np.ndarray) -> np.ndarray | None:
    """The messages as the rows of one (messages, size) uint8 array when all have the first's size
    and its bytes where `fixed` (a bool mask over a message's bytes): the first's layout then holds
    for all. None when they differ."""
    size = len(raws[0])
    if any(len(r) != size for r in raws):
        return None
    rows = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), size)
    kept = rows[:, fixed]
    return rows if (kept == kept[0]).all() else None


def _column(rows: np.ndarray, at: int, n: int, code: str, endian: str) -> np.ndarray:
    """(messages, n) primitives of numpy type `code` ('i4', 'u4', 'f8') from byte `at` of each row."""
    return rows[:, at : at + n * np.dtype(code).itemsize].copy().view(endian + code)


def _stacked(raws: list[memoryview | bytes], cdr: bool, floats_at: int, n_floats: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Messages of one size, identical but for their stamp (and ROS 1 seq) up to `floats_at` (the
    first's layout then holds for all), as (stamps ns int64 (k,), their `n_floats` float64s,
    native, (k, n)); None when they differ."""
    fixed = np.zeros(len(raws[0]), dtype=bool)
    fixed[12:floats_at] = True  # frame ids (their lengths, padding)
    fixed[:4] = cdr  # the encapsulation header (ROS 1: the seq)
    rows = _uniform_rows(raws, fixed)
    if rows is None:
        return None
    endian = cdr_endian(raws[0]) if cdr else "<"
    sec = _column(rows, 4, 1, "i4", endian).ravel().astype(np.int64)
    nsec = _column(rows, 8, 1, "u4", endian).ravel()
    floats = _column(rows, floats_at, n_floats, "f8", endian).astype(np.float64)
    return sec * NS + nsec, floats


def imu_arrays(raws: list[memoryview | bytes], cdr: bool) -> ImuBatch | None:
    """`decode_imu` of each message at once, as one `ImuBatch`, for the usual case of a topic's
    messages: one size and frame id (None otherwise: decode them one by one). Raises as
    `decode_imu` on the first message."""
    endian, _stamp, frame_id, pos = _header(raws[0], cdr)
    _floats(raws[0], pos, endian, cdr, _IMU, "Imu fields")  # the first one's size is right
    got = _stacked(raws, cdr, _cdr_align(pos, 8) if cdr else pos, 37)
    if got is None:
        return None
    stamps, f = got
    return ImuBatch(stamps, frame_id, f[:, 13:16].copy(), f[:, 25:28].copy())


def decode_imu_batch(raws: list[memoryview | bytes], cdr: bool) -> list[ImuSample] | None:
    """`imu_arrays` as one `ImuSample` per message."""
    batch = imu_arrays(raws, cdr)
    return None if batch is None else batch.samples()


def decode_odometry_batch(raws: list[memoryview | bytes], cdr: bool) -> list[Odometry] | None:
    """`odometry_arrays` as one `Odometry` per message."""
    batch = odometry_arrays(raws, cdr)
    return None if batch is None else batch.samples()


def odometry_arrays(raws: list[memoryview | bytes], cdr: bool) -> OdometryBatch | None:
    """`decode_odometry` of each message at once, as one `OdometryBatch` (one size, frame ids and
    valid quaternions; None otherwise: decode them one by one, which skips a bad one; a bad layout
    of the first raises as `decode_odometry`). The same arithmetic as `quat_rows` and
    `decode_odometry`, in the same order: the same bits."""
    endian, _stamp, _frame_id, pos = _header(raws[0], cdr)
    _child, pos = _string(raws[0], _cdr_align(pos, 4) if cdr else pos, endian, cdr)
    _floats(raws[0], pos, endian, cdr, _ODOM, "Odometry fields")
    got = _stacked(raws, cdr, _cdr_align(pos, 8) if cdr else pos, 85)
    if got is None:
        return None
    stamps, f = got
    x, y, z, w = f[:, 3], f[:, 4], f[:, 5], f[:, 6]
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if not (np.isfinite(n) & (n >= 1e-12)).all():
        return None
    x, y, z, w = x / n, y / n, z / n, w / n
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1).reshape(-1, 3, 3)
    vx, vy, vz = f[:, 43], f[:, 44], f[:, 45]
    v_world = np.stack([R[:, k, 0] * vx + R[:, k, 1] * vy + R[:, k, 2] * vz for k in range(3)], axis=1)
    return OdometryBatch(stamps, f[:, 0:3].copy(), R, v_world, f[:, 46:49].copy())


def image_fields(raw: memoryview | bytes, cdr: bool) -> tuple[int, str, str, bool, int, int, int, np.ndarray]:
    """A serialised `sensor_msgs/Image`, its size checked → (stamp ns, frame id, encoding,
    is_bigendian, height, width, step, data as a uint8 view of the message)."""
    endian, stamp_ns, frame_id, pos = _header(raw, cdr)
    if cdr:
        pos = _cdr_align(pos, 4)
    _need(raw, pos + 8, "Image height and width")
    height, width = struct.unpack_from(endian + "II", raw, pos)
    encoding, pos = _string(raw, pos + 8, endian, cdr)
    _need(raw, pos + 1, "Image is_bigendian")
    big = raw[pos] != 0
    pos = _cdr_align(pos + 1, 4) if cdr else pos + 1
    _need(raw, pos + 8, "Image step and data length")
    step, size = struct.unpack_from(endian + "II", raw, pos)
    pos += 8
    _check_size(raw, pos + size, cdr, f"{size} bytes of Image data")
    data = np.frombuffer(raw, dtype=np.uint8, count=size, offset=pos)
    return stamp_ns, frame_id, encoding, big, height, width, step, data


def decode_depth_image(raw: memoryview | bytes, cdr: bool, t_ns: int = 0) -> DepthFrame:  # noqa: ARG001
    """A serialised `sensor_msgs/Image` → `DepthFrame` (as `messages.depth_from_msg`)."""
    return depth_from_image(*image_fields(raw, cdr))


def imu_frame_id(raw: memoryview | bytes, cdr: bool) -> str:
    """The frame id of a serialised `sensor_msgs/Imu`, the whole message checked as `decode_imu` does."""
    return decode_imu(raw, cdr).frame_id


class _Cursor:
    """Sequential reads of a serialised message: CDR (each primitive aligned to its size relative
    to the payload, after the 4-byte encapsulation header) or packed ROS 1. `vary`, if a list,
    collects the byte ranges of the numeric fields read with `numbers` (all but counts, lengths
    and strings)."""

    __slots__ = ("cdr", "endian", "pos", "raw", "vary")

    def __init__(self, raw: memoryview | bytes, endian: str, cdr: bool, pos: int,
                 vary: list[tuple[int, int]] | None = None) -> None:
        self.raw, self.endian, self.cdr, self.pos, self.vary = raw, endian, cdr, pos, vary

    def _at(self, size: int, n: int) -> int:
        pos = _cdr_align(self.pos, size) if self.cdr and size > 1 else self.pos
        _need(self.raw, pos + size * n, "Marker field")
        self.pos = pos + size * n
        return pos

    def numbers(self, size: int, n: int) -> int:
        """Skip `n` numeric primitives of `size` bytes → their offset."""
        pos = self._at(size, n)
        if self.vary is not None:
            self.vary.append((pos, pos + size * n))
        return pos

    def unpack(self, fmt: struct.Struct, size: int) -> tuple[Any, ...]:
        """`fmt` (of primitives all `size` bytes) at the next `size`-aligned position."""
        pos = self._at(size, fmt.size // size)
        return fmt.unpack_from(self.raw, pos)

    def string(self) -> str:
        text, self.pos = _string(self.raw, _cdr_align(self.pos, 4) if self.cdr else self.pos, self.endian, self.cdr)
        return text

    def sequence(self, size: int, per_element: int) -> None:
        """Skip a sequence of elements of `per_element` primitives of `size` bytes."""
        (n,) = self.unpack(_U32[self.endian], 4)
        if n:
            self.numbers(size, per_element * n)

    def header(self) -> tuple[int, str]:
        """Skip a `std_msgs/Header` → (offset of its stamp (sec i32, nsec u32), frame id)."""
        if not self.cdr:
            self.numbers(4, 1)  # seq
        pos = self.numbers(4, 2)
        return pos, self.string()


_U32 = {e: struct.Struct(e + "I") for e in "<>"}
_I32_U32 = {e: struct.Struct(e + "iI") for e in "<>"}
_ID_TYPE_ACTION = {e: struct.Struct(e + "3i") for e in "<>"}
_POSE_SCALE = {e: struct.Struct(e + "10d") for e in "<>"}


def _walk_markers(raw: memoryview | bytes, cdr: bool,
                  vary: list[tuple[int, int]] | None = None) -> tuple[str, list[tuple[int, str, int, int]]]:
    """A serialised `visualization_msgs/MarkerArray`, walked and its size checked → (endian, per
    marker (offset of its stamp, ns, offset of id/type/action, offset of pose and scale)); `vary`
    as `_Cursor`'s."""
    endian = cdr_endian(raw) if cdr else "<"
    c = _Cursor(raw, endian, cdr, 4 if cdr else 0, vary)
    (count,) = c.unpack(_U32[endian], 4)
    markers = []
    for _ in range(count):
        stamp_at, _frame = c.header()
        ns = c.string()
        id_type_action_at = c.numbers(4, 3)
        pose_at = c.numbers(8, 10)  # position, orientation, scale
        c.numbers(4, 4 + 2)  # color (4 f4), lifetime (i32, u32)
        c.numbers(1, 1)  # frame_locked
        c.sequence(8, 3)  # points
        c.sequence(4, 4)  # colors
        if cdr:
            c.string()  # texture_resource
            c.header()  # texture: CompressedImage
            c.string()
            c.sequence(1, 1)
            c.sequence(4, 2)  # uv_coordinates
        c.string()  # text
        c.string()  # mesh_resource
        if cdr:
            c.string()  # mesh_file
            c.sequence(1, 1)
        c.numbers(1, 1)  # mesh_use_embedded_materials
        markers.append((stamp_at, ns, id_type_action_at, pose_at))
    _check_size(raw, c.pos, cdr, f"{count} markers")
    return endian, markers


def decode_obstacles(raw: memoryview | bytes, cdr: bool, t_ns: int) -> ObstacleSet:
    """A serialised `visualization_msgs/MarkerArray` → `ObstacleSet` (as `messages.obstacles_from_msg`)."""
    endian, walked = _walk_markers(raw, cdr)
    markers = []
    for stamp_at, ns, id_type_action_at, pose_at in walked:
        sec, nsec = _I32_U32[endian].unpack_from(raw, stamp_at)
        marker_id, marker_type, action = _ID_TYPE_ACTION[endian].unpack_from(raw, id_type_action_at)
        f = _POSE_SCALE[endian].unpack_from(raw, pose_at)
        markers.append((sec * NS + nsec, ns, marker_id, marker_type, action, f[0:3], f[7]))
    return obstacle_set(markers, t_ns)


def decode_obstacles_batch(raws: list[memoryview | bytes], cdr: bool) -> list[ObstacleSet] | None:
    """`decode_obstacles` of each message at once where all are laid out as the first: one size,
    the same bytes but in the numeric fields (so the same counts, lengths and strings, and the
    first's offsets hold for all). None otherwise, and for an empty first array (its stamp is the
    log time, which this call does not get): then one by one. Raises as `decode_obstacles` on the
    first message."""
    vary: list[tuple[int, int]] = []
    endian, walked = _walk_markers(raws[0], cdr, vary)
    if not walked:
        return None
    fixed = np.ones(len(raws[0]), dtype=bool)
    for a, b in vary:
        fixed[a:b] = False
    rows = _uniform_rows(raws, fixed)
    if rows is None:
        return None
    columns = []
    for stamp_at, ns, id_type_action_at, pose_at in walked:
        stamps = (_column(rows, stamp_at, 1, "i4", endian).ravel().astype(np.int64) * NS
                  + _column(rows, stamp_at + 4, 1, "u4", endian).ravel())
        f = _column(rows, pose_at, 10, "f8", endian).astype(np.float64).tolist()
        columns.append((stamps.tolist(), ns, _column(rows, id_type_action_at, 3, "i4", endian).tolist(), f))
    return [obstacle_set([(stamps[i], ns, *ita[i], tuple(f[i][0:3]), f[i][7]) for stamps, ns, ita, f in columns], 0)
            for i in range(len(raws))]


_F_N = {e: {n: struct.Struct(f"{e}{n}d") for n in (3, 4, 9, 12)} for e in "<>"}
_U32_2 = {e: struct.Struct(e + "2I") for e in "<>"}
_U32_4 = {e: struct.Struct(e + "4I") for e in "<>"}


def camera_info_fields(raw: memoryview | bytes, cdr: bool) -> tuple[int, int, tuple[float, ...], tuple[float, ...], str, str]:
    """A serialised `sensor_msgs/CameraInfo`, its size checked → (width, height, K (9), D, distortion
    model, frame id), for `messages.camera_model` (which checks the values, as for a generic decode)."""
    endian, _stamp, frame_id, pos = _header(raw, cdr)
    c = _Cursor(raw, endian, cdr, pos)
    height, width = c.unpack(_U32_2[endian], 4)
    model = c.string()
    (n,) = c.unpack(_U32[endian], 4)
    d = c.unpack(struct.Struct(f"{endian}{n}d"), 8) if n else ()
    k = c.unpack(_F_N[endian][9], 8)
    c.unpack(_F_N[endian][9], 8)  # R
    c.unpack(_F_N[endian][12], 8)  # P
    c.unpack(_U32_2[endian], 4)  # binning
    c.unpack(_U32_4[endian], 4)  # roi offsets and size
    c._at(1, 1)  # roi.do_rectify
    _check_size(raw, c.pos, cdr, "CameraInfo fields")
    return width, height, k, d, model, frame_id


def decode_camera_info(raw: memoryview | bytes, cdr: bool, t_ns: int = 0) -> CameraModel:  # noqa: ARG001
    """A serialised `sensor_msgs/CameraInfo` → `CameraModel` (as `messages.camera_from_msg`)."""
    return camera_model(*camera_info_fields(raw, cdr))


def decode_tf(raw: memoryview | bytes, cdr: bool, t_ns: int = 0) -> list[Transform]:  # noqa: ARG001
    """A serialised `tf2_msgs/TFMessage` → its transforms (as `messages.transforms_from_msg`)."""
    endian = cdr_endian(raw) if cdr else "<"
    c = _Cursor(raw, endian, cdr, 4 if cdr else 0)
    (count,) = c.unpack(_U32[endian], 4)
    out = []
    for _ in range(count):
        _stamp_at, parent = c.header()
        child = c.string()
        f = c.unpack(_F_N[endian][3], 8) + c.unpack(_F_N[endian][4], 8)
        out.append(transform(parent, child, f[0:3], f[3:7]))
    _check_size(raw, c.pos, cdr, f"{count} transforms")
    return out


def decode_segment(raw: memoryview | bytes, cdr: bool, t_ns: int) -> Segment:
    """A serialised `std_msgs/String` → `Segment` at log time `t_ns` (as `messages.segment_from_msg`)."""
    endian = cdr_endian(raw) if cdr else "<"
    text, pos = _string(raw, 4 if cdr else 0, endian, cdr)
    _check_size(raw, pos, cdr, "String data")
    return Segment(t_ns=t_ns, name=text)


DECODERS: dict[str, Callable[[memoryview | bytes, bool, int], Any]] = {
    IMU_TYPE: decode_imu, ODOMETRY_TYPE: decode_odometry, IMAGE_TYPE: decode_depth_image,
    MARKER_ARRAY_TYPE: decode_obstacles, CAMERA_INFO_TYPE: decode_camera_info, STRING_TYPE: decode_segment,
}
"""The fast decoder of each type, `(raw, cdr, log time ns) → item` (the log time is the stamp of
an empty `MarkerArray`); used where `layout_is_standard` holds."""
BATCH_DECODERS: dict[str, Callable[[list[memoryview | bytes], bool], list[Any] | None]] = {
    IMU_TYPE: decode_imu_batch, ODOMETRY_TYPE: decode_odometry_batch, MARKER_ARRAY_TYPE: decode_obstacles_batch,
}
"""Many messages of one topic at once, `(raws, cdr) → items`, or None where they are not uniform;
the same items as `DECODERS` one by one (tests/io/test_std_codecs.py)."""
ARRAY_DECODERS: dict[str, Callable[[list[memoryview | bytes], bool], ImuBatch | OdometryBatch | None]] = {
    IMU_TYPE: imu_arrays, ODOMETRY_TYPE: odometry_arrays,
}
"""`BATCH_DECODERS` whose items are one batch of arrays for the whole group (`ImuBatch`,
`OdometryBatch`: `Log.iter_streams(..., batches=True)`)."""
