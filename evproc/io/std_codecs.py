"""Struct codecs for the high-rate standard messages: `sensor_msgs/Imu`, `nav_msgs/Odometry` and
`sensor_msgs/Image` (depth).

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
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from evproc.geometry import quat_rows
from evproc.io.event_codecs import _cdr_align, _check_size, _need, _string, parse_header_cdr, parse_header_ros1
from evproc.io.messages import depth_from_image
from evproc.io.typestore import same_definitions
from evproc.types import DepthFrame, ImuSample, Odometry

IMU_TYPE = "sensor_msgs/msg/Imu"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
IMAGE_TYPE = "sensor_msgs/msg/Image"
# every type whose layout the codecs assume, per fast type
LAYOUT_TYPES = {
    IMU_TYPE: (IMU_TYPE, "std_msgs/msg/Header", "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Vector3"),
    ODOMETRY_TYPE: (ODOMETRY_TYPE, "std_msgs/msg/Header", "geometry_msgs/msg/PoseWithCovariance",
                    "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion",
                    "geometry_msgs/msg/TwistWithCovariance", "geometry_msgs/msg/Twist",
                    "geometry_msgs/msg/Vector3"),
    IMAGE_TYPE: (IMAGE_TYPE, "std_msgs/msg/Header"),
}  # fmt: skip
_IMU = {e: struct.Struct(e + "37d") for e in "<>"}
_ODOM = {e: struct.Struct(e + "85d") for e in "<>"}


def layout_is_standard(store: Any, reference: Any) -> dict[str, bool]:
    """Per fast type: are the definitions in `store` (the log's) those of `reference` (rosbags' store)?"""
    return {msgtype: same_definitions(store.fielddefs, reference.fielddefs, names) for msgtype, names in LAYOUT_TYPES.items()}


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


def decode_imu(raw: memoryview | bytes, cdr: bool) -> ImuSample:
    """A serialised `sensor_msgs/Imu` (CDR or ROS 1) → `ImuSample` (IMU frame, rad/s, m/s²)."""
    endian, stamp_ns, frame_id, pos = _header(raw, cdr)
    f = _floats(raw, pos, endian, cdr, _IMU, "Imu fields")
    return ImuSample(stamp_ns, frame_id, np.array(f[13:16]), np.array(f[25:28]))


def decode_odometry(raw: memoryview | bytes, cdr: bool) -> Odometry:
    """A serialised `nav_msgs/Odometry` → `Odometry`: pose in W, twist in the child (body) frame as
    ROS has it, so `v_world = R_world_body · v_body` and `omega_body` is kept in B."""
    endian, stamp_ns, _frame_id, pos = _header(raw, cdr)
    _child, pos = _string(raw, _cdr_align(pos, 4) if cdr else pos, endian, cdr)
    f = _floats(raw, pos, endian, cdr, _ODOM, "Odometry fields")
    R = quat_rows(f[3], f[4], f[5], f[6])
    vx, vy, vz = f[43], f[44], f[45]
    v_world = [r[0] * vx + r[1] * vy + r[2] * vz for r in R]
    return Odometry(stamp_ns, np.array(f[0:3]), np.array(R), np.array(v_world), np.array(f[46:49]))


def decode_depth_image(raw: memoryview | bytes, cdr: bool) -> DepthFrame:
    """A serialised `sensor_msgs/Image` → `DepthFrame` (as `messages.depth_from_msg`)."""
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
    return depth_from_image(stamp_ns, frame_id, encoding, big, height, width, step, data)
