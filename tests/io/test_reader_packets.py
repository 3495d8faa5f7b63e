"""The reader over driver packets interleaved with other streams: packets are decoded in batches
read ahead, and the result equals message-by-message decoding, in log order (needs the shared
recording test_events_1.bag; skipped if absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evproc.io.packet_codecs import PacketDecoder, parse_event_packet
from evproc.io.reader import open_log

BAG1 = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "event_camera_py" / "test_events_1.bag"
TOPIC = "/event_camera/events"


@pytest.fixture(scope="module")
def interleaved(tmp_path_factory):
    """test_events_1's packets with a 1 kHz IMU between them and one corrupt packet (message 100)."""
    if not BAG1.exists():
        pytest.skip("shared recording test_events_1.bag not present")
    from rosbags.rosbag1 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    Imu, Header, Time = (store.types[n] for n in ("sensor_msgs/msg/Imu", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    Quat, Vec = store.types["geometry_msgs/msg/Quaternion"], store.types["geometry_msgs/msg/Vector3"]
    out = tmp_path_factory.mktemp("packets") / "interleaved.bag"
    raws, order = [], []
    with Reader(BAG1) as src, Writer(out) as dst:
        (conn,) = [c for c in src.connections if c.topic == TOPIC]
        ev = dst.add_connection(TOPIC, conn.msgtype, msgdef=conn.msgdef.data, md5sum=conn.digest)
        imu = dst.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        msgs = list(src.messages(connections=[conn]))
        t_first, t_last = msgs[0][1], msgs[-1][1]
        imu_times = list(range(t_first, t_last, 1_000_000))
        k = 0
        for i, (_c, t, raw) in enumerate(msgs):
            while k < len(imu_times) and imu_times[k] < t:
                ti = imu_times[k]
                m = Imu(Header(0, Time(ti // 10**9, ti % 10**9), "imu"), Quat(0.0, 0.0, 0.0, 1.0), np.zeros(9),
                        Vec(0.0, 0.0, float(k)), np.zeros(9), Vec(0.0, 0.0, 9.81), np.zeros(9))
                dst.write(imu, ti, store.serialize_ros1(m, "sensor_msgs/msg/Imu"))
                order.append("imu")
                k += 1
            data = raw if i != 100 else raw[:20]  # truncated: undecodable
            dst.write(ev, t, data)
            if i != 100:
                raws.append(raw)
                order.append("events")
    return out, raws, order


def test_interleaved_packets_equal_message_by_message(interleaved):
    path, raws, order = interleaved
    packets = [parse_event_packet(r, cdr=False) for r in raws]
    dec = PacketDecoder("evt3", 640, 480)
    expected = [dec.decode(p.events, p.time_base, p.stamp_ns, p.is_bigendian)[0] for p in packets]
    with open_log(path) as log:
        items = list(log.iter_streams(["events", "imu"]))
        assert log.stats.undecodable_messages == {TOPIC: 1}
    assert [k for k, _ in items] == order  # log order, the corrupt packet left out
    chunks = [item for k, item in items if k == "events"]
    for got, exp in zip(chunks, expected, strict=True):
        for name in ("t_ns", "x", "y", "p"):
            assert np.array_equal(getattr(got.events, name), getattr(exp, name))
    imu_w = [float(item.omega_imu[2]) for k, item in items if k == "imu"]
    assert imu_w == [float(i) for i in range(order.count("imu"))]


def test_decoder_drops_are_counted_by_the_reader(tmp_path):
    """Packets that claim a 320-pixel-wide sensor: the decoder drops the events at x >= 320 and the
    reader's counters (and the commands' report lines) say how many."""
    if not BAG1.exists():
        pytest.skip("shared recording test_events_1.bag not present")
    import struct

    from rosbags.rosbag1 import Reader, Writer

    from evproc.cli.common import read_report

    out = tmp_path / "narrow.bag"
    raws = []
    with Reader(BAG1) as src, Writer(out) as dst:
        (conn,) = [c for c in src.connections if c.topic == TOPIC]
        ev = dst.add_connection(TOPIC, conn.msgtype, msgdef=conn.msgdef.data, md5sum=conn.digest)
        for _c, t, raw in src.messages(connections=[conn]):
            raws.append(raw)
            (n_frame,) = struct.unpack_from("<I", raw, 12)
            at = 12 + 4 + n_frame + 4  # header (seq, stamp, frame_id), height, then width
            assert struct.unpack_from("<I", raw, at)[0] == 640
            dst.write(ev, t, raw[:at] + struct.pack("<I", 320) + raw[at + 4 :])
    dec = PacketDecoder("evt3", 640, 480)
    packets = [parse_event_packet(r, cdr=False) for r in raws]
    wide = [dec.decode(p.events, p.time_base, p.stamp_ns, p.is_bigendian)[0] for p in packets]
    beyond = sum(int(np.count_nonzero(e.x >= 320)) for e in wide)
    with open_log(out) as log:
        n = sum(len(item.events) for _k, item in log.iter_streams(["events"]))
        assert beyond > 1000 and log.stats.packet_events_out_of_bounds == beyond
        assert n == sum(len(e) for e in wide) - beyond
        assert f"the packet decoder dropped {beyond} events outside the packets' width x height" in read_report(log)
