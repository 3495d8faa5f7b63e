"""`std_codecs` (struct decoders for Imu and Odometry) against rosbags' deserialisers + the generic
conversion, in ROS 1, CDR little- and big-endian, with frame ids of every length mod 8."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from evproc.errors import InputError
from evproc.io import messages, std_codecs
from evproc.io.errors import DecodeError

ROS1, ROS2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)


def _header(store, rng, k: int):
    T, H = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    stamp = T(int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, 10**9)))
    frame = "f" * k
    return H(0, stamp, frame) if store is ROS1 else H(stamp, frame)


def _imu(store, rng, k: int):
    t = store.types
    V, Q = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
    return t["sensor_msgs/msg/Imu"](_header(store, rng, k), Q(*rng.normal(size=4)), rng.normal(size=9),
                                    V(*rng.normal(size=3)), rng.normal(size=9), V(*rng.normal(size=3)),
                                    rng.normal(size=9))  # fmt: skip


def _odometry(store, rng, k: int, j: int):
    t = store.types
    V, Q, P = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Point"]
    pose = t["geometry_msgs/msg/PoseWithCovariance"](t["geometry_msgs/msg/Pose"](P(*rng.normal(size=3)), Q(*rng.normal(size=4))),
                                                      rng.normal(size=36))  # fmt: skip
    twist = t["geometry_msgs/msg/TwistWithCovariance"](t["geometry_msgs/msg/Twist"](V(*rng.normal(size=3)), V(*rng.normal(size=3))),
                                                        rng.normal(size=36))  # fmt: skip
    return t["nav_msgs/msg/Odometry"](_header(store, rng, k), "c" * j, pose, twist)


SERIALISATIONS = [("ros1", False, True), ("cdr-le", True, True), ("cdr-be", True, False)]


def _serialise(store, msg, msgtype: str, cdr: bool, little: bool) -> bytes:
    if not cdr:
        return bytes(store.serialize_ros1(msg, msgtype))
    return bytes(store.serialize_cdr(msg, msgtype, little_endian=little))


def _same(a, b) -> None:
    for name in a.__slots__:
        u, v = getattr(a, name), getattr(b, name)
        if isinstance(u, np.ndarray):
            np.testing.assert_allclose(u, v, rtol=1e-14, atol=1e-15)
        else:
            assert u == v, name


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
def test_imu_equals_generic(name, cdr, little):
    store = ROS2 if cdr else ROS1
    rng = np.random.default_rng(1)
    for k in range(9):
        msg = _imu(store, rng, k)
        raw = _serialise(store, msg, std_codecs.IMU_TYPE, cdr, little)
        _same(std_codecs.decode_imu(raw, cdr), messages.imu_from_msg(msg))


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
def test_odometry_equals_generic(name, cdr, little):
    store = ROS2 if cdr else ROS1
    rng = np.random.default_rng(2)
    for k in range(5):
        for j in range(5):
            msg = _odometry(store, rng, k, j)
            raw = _serialise(store, msg, std_codecs.ODOMETRY_TYPE, cdr, little)
            _same(std_codecs.decode_odometry(raw, cdr), messages.odometry_from_msg(msg))


def test_truncated_padded_and_zero_quaternion():
    rng = np.random.default_rng(3)
    msg = _odometry(ROS2, rng, 3, 2)
    raw = _serialise(ROS2, msg, std_codecs.ODOMETRY_TYPE, True, True)
    with pytest.raises(DecodeError, match="truncated"):
        std_codecs.decode_odometry(raw[:-8], True)
    with pytest.raises(DecodeError, match="size mismatch"):
        std_codecs.decode_odometry(raw + bytes(8), True)
    q = ROS2.types["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 0.0)
    msg.pose.pose.orientation = q
    with pytest.raises(InputError, match="quaternion"):
        std_codecs.decode_odometry(_serialise(ROS2, msg, std_codecs.ODOMETRY_TYPE, True, True), True)


def test_layout_check_refuses_a_changed_definition():
    from rosbags.typesys import get_types_from_msg

    assert std_codecs.layout_is_standard(ROS2, ROS2.fielddefs) == dict.fromkeys(std_codecs.LAYOUT_TYPES, True)
    store = get_typestore(Stores.EMPTY)  # a log that reuses the name with another layout
    store.register({n: ROS2.fielddefs[n] for n in std_codecs.LAYOUT_TYPES[std_codecs.ODOMETRY_TYPE]})
    store.register(get_types_from_msg("std_msgs/Header header\nfloat32[4] orientation", std_codecs.IMU_TYPE))
    assert std_codecs.layout_is_standard(store, ROS2.fielddefs) == {
        **dict.fromkeys(std_codecs.LAYOUT_TYPES, False), std_codecs.ODOMETRY_TYPE: True}
    assert std_codecs.layout_is_standard(store.fielddefs, ROS2.fielddefs) == std_codecs.layout_is_standard(store, ROS2.fielddefs)


def _image(store, rng, k: int, encoding: str, big: bool, pad: int):
    h, w = 3, 5
    if encoding == "32FC1":
        img = rng.uniform(0.2, 20.0, size=(h, w)).astype(np.float32)
        img.flat[[0, 3, 7, 11]] = [np.nan, 0.0, -1.0, np.inf]
        dtype = np.dtype(">f4" if big else "<f4")
    else:
        img = rng.integers(1, 60000, size=(h, w)).astype(np.uint16)
        img.flat[[2, 9]] = 0
        dtype = np.dtype(">u2" if big else "<u2")
    rows = np.zeros((h, w * dtype.itemsize + pad), dtype=np.uint8)
    rows[:, : w * dtype.itemsize] = img.astype(dtype).view(np.uint8).reshape(h, -1)
    return store.types["sensor_msgs/msg/Image"](_header(store, rng, k), h, w, encoding, int(big),
                                                 w * dtype.itemsize + pad, rows.ravel())


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
@pytest.mark.parametrize("encoding", ["32FC1", "16UC1", "mono16"])
def test_depth_image_equals_generic(name, cdr, little, encoding):
    store = ROS2 if cdr else ROS1
    rng = np.random.default_rng(4)
    for k in range(5):
        for big in (False, True):
            for pad in (0, 3):
                msg = _image(store, rng, k, encoding, big, pad)
                raw = _serialise(store, msg, std_codecs.IMAGE_TYPE, cdr, little)
                ours, ref = std_codecs.decode_depth_image(raw, cdr), messages.depth_from_msg(msg)
                assert (ours.t_ns, ours.frame_id) == (ref.t_ns, ref.frame_id)
                assert ours.depth_m.dtype == np.float32 and ours.depth_m.shape == (3, 5)
                np.testing.assert_array_equal(ours.depth_m, ref.depth_m)  # NaNs at the same places
                assert np.isnan(ours.depth_m).sum() == (4 if encoding == "32FC1" else 2)


def test_depth_image_bad_input():
    rng = np.random.default_rng(5)
    raw = _serialise(ROS2, _image(ROS2, rng, 2, "32FC1", False, 0), std_codecs.IMAGE_TYPE, True, True)
    with pytest.raises(DecodeError, match="truncated"):
        std_codecs.decode_depth_image(raw[:-4], True)
    with pytest.raises(DecodeError, match="size mismatch"):
        std_codecs.decode_depth_image(raw + bytes(8), True)
    msg = _image(ROS2, rng, 2, "32FC1", False, 0)
    msg.encoding = "rgb8"
    with pytest.raises(DecodeError, match="encoding 'rgb8'"):
        std_codecs.decode_depth_image(_serialise(ROS2, msg, std_codecs.IMAGE_TYPE, True, True), True)
    msg = _image(ROS2, rng, 2, "16UC1", False, 0)
    msg.step = 4  # shorter than a row
    with pytest.raises(DecodeError, match="too short"):
        std_codecs.decode_depth_image(_serialise(ROS2, msg, std_codecs.IMAGE_TYPE, True, True), True)


def _marker(store, rng, k: int, ns: str, mtype: int, action: int, extras: bool):
    t = store.types
    P, Q, V = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Vector3"]
    C, D = t["std_msgs/msg/ColorRGBA"], t["builtin_interfaces/msg/Duration"]
    n = 3 if extras else 0
    fields = dict(
        header=_header(store, rng, k), ns=ns, id=int(rng.integers(0, 1000)), type=mtype, action=action,
        pose=t["geometry_msgs/msg/Pose"](P(*rng.normal(size=3)), Q(*rng.normal(size=4))),
        scale=V(*rng.uniform(0.1, 2.0, size=3)), color=C(*rng.uniform(size=4).astype(np.float32)),
        lifetime=D(int(rng.integers(0, 9)), int(rng.integers(0, 10**9))), frame_locked=bool(extras),
        points=[P(*rng.normal(size=3)) for _ in range(n)],
        colors=[C(*rng.uniform(size=4).astype(np.float32)) for _ in range(n)],
        text="label" * k, mesh_resource="package://m" * (k % 2), mesh_use_embedded_materials=extras)
    if store is ROS2:
        fields.update(
            texture_resource="tex" * (k % 3),
            texture=t["sensor_msgs/msg/CompressedImage"](_header(store, rng, k + 1), "png" * (k % 2),
                                                          np.arange(k * 5, dtype=np.uint8)),
            uv_coordinates=[t["visualization_msgs/msg/UVCoordinate"](*rng.uniform(size=2).astype(np.float32))
                            for _ in range(n)],
            mesh_file=t["visualization_msgs/msg/MeshFile"]("f" * k, np.arange(k, dtype=np.uint8)))
    return t["visualization_msgs/msg/Marker"](**fields)


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
def test_obstacles_equal_generic(name, cdr, little):
    from evproc.io.messages import MARKER_ADD, MARKER_SPHERE, OBSTACLE_NS

    store = ROS2 if cdr else ROS1
    rng = np.random.default_rng(6)
    kinds = [(OBSTACLE_NS, MARKER_SPHERE, MARKER_ADD), ("other", MARKER_SPHERE, MARKER_ADD),
             (OBSTACLE_NS, 1, MARKER_ADD), (OBSTACLE_NS, MARKER_SPHERE, 2)]
    n_obstacles = 0
    for k in range(7):
        markers = [_marker(store, rng, k + j, *kinds[(k + j) % len(kinds)], extras=bool((k + j) % 2))
                   for j in range(1 + k % 4)]
        msg = store.types[std_codecs.MARKER_ARRAY_TYPE](markers)
        raw = _serialise(store, msg, std_codecs.MARKER_ARRAY_TYPE, cdr, little)
        ours, ref = std_codecs.decode_obstacles(raw, cdr, 77), messages.obstacles_from_msg(msg, 77)
        assert ours.t_ns == ref.t_ns and len(ours.obstacles) == len(ref.obstacles)
        for a, b in zip(ours.obstacles, ref.obstacles, strict=True):
            assert (a.id, a.radius_m) == (b.id, b.radius_m)
            np.testing.assert_array_equal(a.centre_world_m, b.centre_world_m)
        n_obstacles += len(ours.obstacles)
    assert n_obstacles >= 2  # the filter kept some and dropped others


def test_obstacles_bad_input_and_layout_check():
    from evproc.io.messages import MARKER_ADD, MARKER_SPHERE, OBSTACLE_NS

    rng = np.random.default_rng(7)
    msg = ROS2.types[std_codecs.MARKER_ARRAY_TYPE]([_marker(ROS2, rng, 3, OBSTACLE_NS, MARKER_SPHERE, MARKER_ADD, True)])
    raw = _serialise(ROS2, msg, std_codecs.MARKER_ARRAY_TYPE, True, True)
    for cut in (8, len(raw) // 2, len(raw) - 1):
        with pytest.raises(DecodeError, match="truncated"):
            std_codecs.decode_obstacles(raw[:cut], True, 0)
    with pytest.raises(DecodeError, match="size mismatch"):
        std_codecs.decode_obstacles(raw + bytes(8), True, 0)
    assert std_codecs.layout_is_standard(ROS1, ROS1.fielddefs)[std_codecs.MARKER_ARRAY_TYPE]  # no MeshFile in ROS 1
    # a ROS 2 log with ROS 1's Marker (no texture, no mesh_file) is not read with the ROS 2 layout
    store = get_typestore(Stores.EMPTY)
    marker = "visualization_msgs/msg/Marker"
    store.register({marker: ROS1.fielddefs[marker]})
    store.register({n: ROS2.fielddefs[n] for n in std_codecs.LAYOUT_TYPES[std_codecs.MARKER_ARRAY_TYPE] if n != marker})
    assert not std_codecs.layout_is_standard(store, ROS2.fielddefs)[std_codecs.MARKER_ARRAY_TYPE]


def _bits_equal(a, b) -> None:
    """The same fields to the bit (a batch must not differ from one by one in any digit)."""
    assert type(a) is type(b)
    for name in a.__slots__:
        u, v = getattr(a, name), getattr(b, name)
        if isinstance(u, np.ndarray):
            assert u.dtype == v.dtype and u.shape == v.shape and u.tobytes() == v.tobytes(), name
        else:
            assert u == v and type(u) is type(v), name


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
def test_batches_equal_one_by_one(name, cdr, little):
    store = ROS2 if cdr else ROS1
    rng = np.random.default_rng(5)
    for msgtype, make, one, batch in [
        (std_codecs.IMU_TYPE, lambda: _imu(store, rng, 5), std_codecs.decode_imu, std_codecs.decode_imu_batch),
        (std_codecs.ODOMETRY_TYPE, lambda: _odometry(store, rng, 3, 6), std_codecs.decode_odometry,
         std_codecs.decode_odometry_batch),
    ]:
        raws = [_serialise(store, make(), msgtype, cdr, little) for _ in range(40)]
        if not cdr:  # ROS 1 seq differs per message and is not part of the layout
            raws = [bytes([k]) + r[1:] for k, r in enumerate(raws)]
        got = batch([memoryview(r) for r in raws], cdr)
        assert got is not None and len(got) == 40
        for raw, item in zip(raws, got, strict=True):
            _bits_equal(item, one(raw, cdr))


def test_batches_refuse_what_is_not_uniform():
    rng = np.random.default_rng(6)
    imu = [_serialise(ROS2, _imu(ROS2, rng, 4), std_codecs.IMU_TYPE, True, True) for _ in range(3)]
    assert std_codecs.decode_imu_batch(imu, True) is not None
    other_size = _serialise(ROS2, _imu(ROS2, rng, 9), std_codecs.IMU_TYPE, True, True)
    assert std_codecs.decode_imu_batch([*imu, other_size], True) is None
    same_size = bytearray(imu[0])
    same_size[16] = ord("g")  # another frame id of the same length
    assert std_codecs.decode_imu_batch([*imu, bytes(same_size)], True) is None
    odo = [_odometry(ROS2, rng, 2, 3) for _ in range(3)]
    odo[1].pose.pose.orientation = ROS2.types["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 0.0)
    raws = [_serialise(ROS2, m, std_codecs.ODOMETRY_TYPE, True, True) for m in odo]
    assert std_codecs.decode_odometry_batch(raws, True) is None  # one by one skips just that one
    assert std_codecs.decode_odometry_batch(raws[1:], True) is None  # a bad first one too
    with pytest.raises(DecodeError, match="truncated"):
        std_codecs.decode_imu_batch([imu[0][:-8], imu[1]], True)


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
def test_camera_info_tf_and_string_equal_generic(name, cdr, little):
    """The struct codecs read at opening (CameraInfo, TFMessage) and for the segments (String)
    give what the generic decode does; ROS 1's TFMessage is evproc's bundled definition."""
    from evproc.io.typestore import ros1_typestore, ros2_typestore

    store = ros2_typestore() if cdr else ros1_typestore()
    t = store.types
    rng = np.random.default_rng(7)

    def _header(_store, rng, k):  # (this store is not the module's ROS1 / ROS2 object)
        stamp = t["builtin_interfaces/msg/Time"](int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, 10**9)))
        H = t["std_msgs/msg/Header"]
        return H(0, stamp, "f" * k) if not cdr else H(stamp, "f" * k)

    for k in range(6):
        d = rng.normal(size=k)  # 0..5 coefficients (an empty sequence too)
        K = np.array([200.0 + k, 0, 120.5, 0, 199.0, 90.25, 0, 0, 1])
        roi = t["sensor_msgs/msg/RegionOfInterest"](1, 2, 3, 4, bool(k % 2))
        fields = dict(header=_header(store, rng, k), height=180 + k, width=240, distortion_model="plumb_bob" * (k % 2),
                      binning_x=0, binning_y=1, roi=roi)
        names = ("D", "K", "R", "P") if not cdr else ("d", "k", "r", "p")
        fields.update(dict(zip(names, (d, K, np.eye(3).ravel(), rng.normal(size=12)), strict=True)))
        msg = t["sensor_msgs/msg/CameraInfo"](**fields)
        raw = _serialise(store, msg, std_codecs.CAMERA_INFO_TYPE, cdr, little)
        ours, ref = std_codecs.decode_camera_info(raw, cdr), messages.camera_from_msg(msg)
        assert (ours.width, ours.height, ours.distortion_model, ours.frame_id) == \
            (ref.width, ref.height, ref.distortion_model, ref.frame_id)
        np.testing.assert_array_equal(ours.K, ref.K)
        np.testing.assert_array_equal(ours.D, ref.D)
        with pytest.raises(DecodeError):
            std_codecs.decode_camera_info(raw[:-6], cdr)
    TS, TF = t["geometry_msgs/msg/TransformStamped"], t["tf2_msgs/msg/TFMessage"]
    V, Q, T = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Transform"]
    tfs = [TS(_header(store, rng, j), "/child" * j, T(V(*rng.normal(size=3)), Q(*rng.normal(size=4))))
           for j in range(4)]
    msg = TF(tfs)
    raw = _serialise(store, msg, std_codecs.TF_TYPE, cdr, little)
    ours, ref = std_codecs.decode_tf(raw, cdr), messages.transforms_from_msg(msg)
    assert [(a.parent, a.child) for a in ours] == [(b.parent, b.child) for b in ref]
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    for text in ("", "forward", "héllo"):
        raw = _serialise(store, t["std_msgs/msg/String"](text), std_codecs.STRING_TYPE, cdr, little)
        assert std_codecs.decode_segment(raw, cdr, 5) == messages.segment_from_msg(t["std_msgs/msg/String"](text), 5)


@pytest.mark.parametrize(("name", "cdr", "little"), SERIALISATIONS)
def test_marker_batches_equal_one_by_one_and_refuse_other_layouts(name, cdr, little):
    """The ground-truth markers of one layout decode at once to the bits of one by one; a message
    laid out otherwise (another string of the same length, another text length, no marker) makes
    the group go one by one."""
    from evproc.io.messages import MARKER_ADD, MARKER_SPHERE, OBSTACLE_NS

    store = ROS2 if cdr else ROS1
    rng = np.random.default_rng(8)

    def array(k: int, ns: str = OBSTACLE_NS, n: int = 2):
        return store.types[std_codecs.MARKER_ARRAY_TYPE](
            [_marker(store, rng, k, ns, MARKER_SPHERE, MARKER_ADD, extras=True) for _ in range(n)])

    raws = [_serialise(store, array(5), std_codecs.MARKER_ARRAY_TYPE, cdr, little) for _ in range(30)]
    if not cdr:  # ROS 1: the header's seq (after the count) differs per message
        raws = [r[:4] + bytes([k]) + r[5:] for k, r in enumerate(raws)]
    got = std_codecs.decode_obstacles_batch([memoryview(r) for r in raws], cdr)
    assert got is not None and len(got) == 30
    for raw, item in zip(raws, got, strict=True):
        one = std_codecs.decode_obstacles(raw, cdr, 0)
        assert item.t_ns == one.t_ns and len(item.obstacles) == len(one.obstacles) == 2
        for a, b in zip(item.obstacles, one.obstacles, strict=True):
            _bits_equal(a, b)
    assert len({o.t_ns for o in got}) > 1 and len({o.obstacles[0].id for o in got}) > 1  # not one value for all
    others = [_serialise(store, array(5, ns="obstaclf"), std_codecs.MARKER_ARRAY_TYPE, cdr, little),
              _serialise(store, array(6), std_codecs.MARKER_ARRAY_TYPE, cdr, little)]
    for other in others:
        assert std_codecs.decode_obstacles_batch([*raws[:3], other], cdr) is None
    empty = _serialise(store, array(5, n=0), std_codecs.MARKER_ARRAY_TYPE, cdr, little)
    assert std_codecs.decode_obstacles_batch([empty, empty], cdr) is None  # its stamp is the log time
    with pytest.raises(DecodeError, match="truncated"):
        std_codecs.decode_obstacles_batch([raws[0][:-3], raws[1]], cdr)
