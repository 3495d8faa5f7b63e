"""The small messages: ROS objects (rosbags) <-> evproc types, for both ROS 1 and ROS 2 stores.

Readers call `*_from_msg` on messages deserialised by rosbags; writers call `*_to_msg` with the
type store of the output format (ROS 1 and ROS 2 definitions differ: `Header.seq`, `CameraInfo.K`
vs `k`, extra `Marker` fields), so one builder, `make`, fills any store's classes by field name.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from evproc.geometry import matrix_to_quat, quat_to_matrix
from evproc.io.errors import DecodeError
from evproc.types import (
    CameraModel,
    DepthFrame,
    ImuSample,
    Obstacle,
    ObstacleSet,
    Odometry,
    Segment,
    Transform,
)

NS = 1_000_000_000
_NUMPY = {
    "bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
    "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32,
    "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64,
}  # fmt: skip
MARKER_SPHERE = 2
MARKER_ADD = 0
OBSTACLE_NS = "obstacle"


# --- generic builder ----------------------------------------------------------------------------
def _default(store: Typestore, desc: tuple[Any, Any]) -> Any:
    kind, arg = desc
    if kind == Nodetype.BASE:
        name = arg[0]
        return "" if name == "string" else False if name == "bool" else 0.0 if name.startswith("float") else 0
    if kind == Nodetype.NAME:
        return make(store, arg)
    (sub_kind, sub_arg), count = arg
    if sub_kind == Nodetype.BASE and sub_arg[0] in _NUMPY:
        return np.zeros(count if kind == Nodetype.ARRAY else 0, dtype=_NUMPY[sub_arg[0]])
    return [_default(store, (sub_kind, sub_arg)) for _ in range(count if kind == Nodetype.ARRAY else 0)]


def make(store: Typestore, typename: str, **fields: Any) -> Any:
    """Build a message of `store`'s `typename`; unspecified fields get zero values.

    Field names match case-insensitively (`k=` fills ROS 1 `K`); unknown names are ignored, so one
    call serves both ROS generations. Numeric arrays are converted to the field's numpy dtype.
    """
    given = {k.lower(): v for k, v in fields.items()}
    cls = store.types[typename]
    kwargs = {}
    for name, desc in store.fielddefs[typename][1]:
        if name.lower() in given:
            value = given[name.lower()]
            kind, arg = desc
            if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE) and arg[0][0] == Nodetype.BASE and arg[0][1][0] in _NUMPY:
                value = np.asarray(value, dtype=_NUMPY[arg[0][1][0]])
            kwargs[name] = value
        else:
            kwargs[name] = _default(store, desc)
    return cls(**kwargs)


def stamp(store: Typestore, t_ns: int) -> Any:
    sec, nsec = divmod(int(t_ns), NS)
    return make(store, "builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)


def header(store: Typestore, t_ns: int, frame_id: str) -> Any:
    return make(store, "std_msgs/msg/Header", stamp=stamp(store, t_ns), frame_id=frame_id)


def stamp_ns(msg_header: Any) -> int:
    """Header stamp → int64 ns."""
    return int(msg_header.stamp.sec) * NS + int(msg_header.stamp.nanosec)


def _vec3(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _get(msg: Any, name: str) -> Any:
    """Field by ROS 2 name, falling back to the ROS 1 upper-case spelling (`k` / `K`)."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


# --- readers ------------------------------------------------------------------------------------
def imu_from_msg(msg: Any) -> ImuSample:
    return ImuSample(
        t_ns=stamp_ns(msg.header),
        frame_id=msg.header.frame_id,
        omega_imu=_vec3(msg.angular_velocity),
        accel_imu=_vec3(msg.linear_acceleration),
    )


def camera_from_msg(msg: Any) -> CameraModel:
    """`sensor_msgs/CameraInfo` → `CameraModel`. Raises `DecodeError` on a size or K that cannot be used."""
    return camera_model(int(msg.width), int(msg.height), _get(msg, "k"), _get(msg, "d"), msg.distortion_model,
                        msg.header.frame_id)


def camera_model(width: int, height: int, k: Any, d: Any, distortion_model: str, frame_id: str) -> CameraModel:
    """The fields of a `sensor_msgs/CameraInfo` → `CameraModel` (`camera_from_msg`, and the struct
    decoder of `std_codecs`). Raises `DecodeError` on a size or K that cannot be used."""
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    D = np.asarray(d, dtype=np.float64)
    if width <= 0 or height <= 0:
        raise DecodeError(f"CameraInfo has an invalid size {width}x{height}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DecodeError("CameraInfo has no focal length (K is zero)")
    model = distortion_model or ("plumb_bob" if D.size else "none")
    return CameraModel(width=width, height=height, K=K, D=D, distortion_model=model, frame_id=frame_id)


def depth_from_msg(msg: Any) -> DepthFrame:
    """`sensor_msgs/Image` 32FC1 (m, NaN invalid) or 16UC1 (mm, 0 invalid) → metres, NaN invalid."""
    return depth_from_image(stamp_ns(msg.header), msg.header.frame_id, msg.encoding, bool(msg.is_bigendian),
                            int(msg.height), int(msg.width), int(msg.step), np.asarray(msg.data, dtype=np.uint8))


_DEPTH_DTYPES = {"32FC1": np.dtype("f4"), "16UC1": np.dtype("u2"), "MONO16": np.dtype("u2")}


def depth_from_image(t_ns: int, frame_id: str, encoding: str, is_bigendian: bool, height: int, width: int,
                     step: int, data: np.ndarray) -> DepthFrame:
    """The fields of a depth `Image` (`data` uint8) → a frame of metres (float32), NaN where
    invalid (16UC1: 0; 32FC1: not finite or <= 0), converted when first used."""
    base = _DEPTH_DTYPES.get(encoding.upper())
    if base is None:
        raise DecodeError(f"depth image encoding {encoding!r} is not 32FC1 or 16UC1")
    dtype = base.newbyteorder(">" if is_bigendian else "<")
    h, w = height, width
    if step < w * dtype.itemsize or data.size < step * h:
        raise DecodeError(f"depth image data too short for {w}x{h} (step {step}, {data.size} bytes)")
    rows = data[: step * h].reshape(h, step)[:, : w * dtype.itemsize]
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    if dtype.kind == "u":  # millimetres (a copy, native order): metres when first used
        return DepthFrame.from_millimetres(t_ns, frame_id, img.astype(np.uint16))
    return DepthFrame.from_metres(t_ns, frame_id, img)  # metres (native, NaN) when first used


def transforms_from_msg(msg: Any) -> list[Transform]:
    out = []
    for tf in msg.transforms:
        r, v = tf.transform.rotation, tf.transform.translation
        out.append(transform(tf.header.frame_id, tf.child_frame_id, (v.x, v.y, v.z), (r.x, r.y, r.z, r.w)))
    return out


def transform(parent: str, child: str, translation: Any, rotation_xyzw: Any) -> Transform:
    """One `geometry_msgs/TransformStamped`'s frames and transform → `Transform`
    (`transforms_from_msg`, and the struct decoder of `std_codecs`); `InputError` on a bad quaternion."""
    return Transform(parent=parent.lstrip("/"), child=child.lstrip("/"), R=quat_to_matrix(np.array(rotation_xyzw)),
                     t=np.array(translation, dtype=np.float64))


def odometry_from_msg(msg: Any) -> Odometry:
    """`nav_msgs/Odometry` (twist in child frame, ROS convention) or `geometry_msgs/PoseStamped`."""
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    o = pose.orientation
    R = quat_to_matrix(np.array([o.x, o.y, o.z, o.w]))
    v_world = omega_body = None
    if hasattr(msg, "twist"):
        v_body = _vec3(msg.twist.twist.linear)
        v_world = R @ v_body
        omega_body = _vec3(msg.twist.twist.angular)
    return Odometry(stamp_ns(msg.header), _vec3(pose.position), R, v_world, omega_body)


def obstacles_from_msg(msg: Any, t_ns: int) -> ObstacleSet:
    """SPHERE markers of namespace `obstacle` (scale = diameter) → `ObstacleSet`."""
    p = [m.pose.position for m in msg.markers]
    return obstacle_set([(stamp_ns(m.header), m.ns, int(m.id), int(m.type), int(m.action), (q.x, q.y, q.z),
                          float(m.scale.x)) for m, q in zip(msg.markers, p, strict=True)], t_ns)


def obstacle_set(markers: list[tuple[int, str, int, int, int, tuple[float, float, float], float]],
                 t_ns: int) -> ObstacleSet:
    """The markers (stamp ns, ns, id, type, action, position, scale x) of a `MarkerArray` → its
    `ObstacleSet`: the SPHERE markers of namespace `obstacle` added, radius = scale / 2, stamped with
    the first marker's stamp (`t_ns`, the log time, when there is none)."""
    obstacles = tuple(Obstacle(marker_id, np.array(position, dtype=np.float64), diameter / 2.0)
                      for _s, ns, marker_id, kind, action, position, diameter in markers
                      if kind == MARKER_SPHERE and ns == OBSTACLE_NS and action == MARKER_ADD)
    return ObstacleSet(t_ns=markers[0][0] if markers else t_ns, obstacles=obstacles)


def segment_from_msg(msg: Any, t_ns: int) -> Segment:
    return Segment(t_ns=t_ns, name=str(msg.data))


# --- writers ------------------------------------------------------------------------------------
def _vector3(store: Typestore, v: np.ndarray) -> Any:
    return make(store, "geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(store: Typestore, v: np.ndarray) -> Any:
    return make(store, "geometry_msgs/msg/Point", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(store: Typestore, R: np.ndarray) -> Any:
    x, y, z, w = matrix_to_quat(R)
    return make(store, "geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)


def imu_to_msg(store: Typestore, s: ImuSample) -> Any:
    return make(
        store,
        "sensor_msgs/msg/Imu",
        header=header(store, s.t_ns, s.frame_id),
        orientation=make(store, "geometry_msgs/msg/Quaternion", w=1.0),
        orientation_covariance=np.array([-1.0] + [0.0] * 8),  # orientation not provided (REP 145)
        angular_velocity=_vector3(store, s.omega_imu),
        linear_acceleration=_vector3(store, s.accel_imu),
    )


def depth_to_msg(store: Typestore, f: DepthFrame) -> Any:
    img = np.ascontiguousarray(f.depth_m, dtype="<f4")
    h, w = img.shape
    return make(
        store,
        "sensor_msgs/msg/Image",
        header=header(store, f.t_ns, f.frame_id),
        height=h, width=w, encoding="32FC1", is_bigendian=0, step=4 * w,
        data=img.view(np.uint8).reshape(-1),
    )  # fmt: skip


def camera_to_msg(store: Typestore, t_ns: int, cam: CameraModel) -> Any:
    K = np.asarray(cam.K, dtype=np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    return make(
        store,
        "sensor_msgs/msg/CameraInfo",
        header=header(store, t_ns, cam.frame_id),
        height=cam.height, width=cam.width, distortion_model=cam.distortion_model,
        d=np.asarray(cam.D, dtype=np.float64), k=K.reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1),
    )  # fmt: skip


def tf_to_msg(store: Typestore, t_ns: int, transforms: list[Transform]) -> Any:
    items = [
        make(
            store,
            "geometry_msgs/msg/TransformStamped",
            header=header(store, t_ns, tf.parent),
            child_frame_id=tf.child,
            transform=make(store, "geometry_msgs/msg/Transform", translation=_vector3(store, tf.t), rotation=_quat(store, tf.R)),
        )
        for tf in transforms
    ]
    return make(store, "tf2_msgs/msg/TFMessage", transforms=items)


def odometry_to_msg(store: Typestore, od: Odometry, frame_id: str, child_frame_id: str) -> Any:
    """`nav_msgs/Odometry`; the twist is written in the child (body) frame as ROS specifies."""
    R = np.asarray(od.R_world_body)
    v_body = R.T @ od.v_world_m_s if od.v_world_m_s is not None else np.zeros(3)
    w_body = od.omega_body if od.omega_body is not None else np.zeros(3)
    pose = make(store, "geometry_msgs/msg/Pose", position=_point(store, od.p_world_m), orientation=_quat(store, R))
    twist = make(store, "geometry_msgs/msg/Twist", linear=_vector3(store, v_body), angular=_vector3(store, w_body))
    return make(
        store,
        "nav_msgs/msg/Odometry",
        header=header(store, od.t_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=make(store, "geometry_msgs/msg/PoseWithCovariance", pose=pose),
        twist=make(store, "geometry_msgs/msg/TwistWithCovariance", twist=twist),
    )


def obstacles_to_msg(store: Typestore, obs: ObstacleSet, frame_id: str) -> Any:
    markers = []
    for o in obs.obstacles:
        d = 2.0 * o.radius_m
        markers.append(
            make(
                store,
                "visualization_msgs/msg/Marker",
                header=header(store, obs.t_ns, frame_id),
                ns=OBSTACLE_NS, id=int(o.id), type=MARKER_SPHERE, action=MARKER_ADD,
                pose=make(store, "geometry_msgs/msg/Pose", position=_point(store, o.centre_world_m),
                          orientation=make(store, "geometry_msgs/msg/Quaternion", w=1.0)),
                scale=make(store, "geometry_msgs/msg/Vector3", x=d, y=d, z=d),
                color=make(store, "std_msgs/msg/ColorRGBA", r=1.0, g=0.3, b=0.1, a=1.0),
            )  # fmt: skip
        )
    return make(store, "visualization_msgs/msg/MarkerArray", markers=markers)


def segment_to_msg(store: Typestore, seg: Segment) -> Any:
    return make(store, "std_msgs/msg/String", data=seg.name)
