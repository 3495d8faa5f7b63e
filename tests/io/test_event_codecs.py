"""The numpy event codecs equal rosbags' own serialisers, byte for byte and value for value."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evproc.io import event_codecs
from evproc.io.errors import DecodeError
from evproc.io.typestore import ros1_typestore, ros2_typestore
from evproc.types import Events

TS2 = ros2_typestore()
TS1 = ros1_typestore()
NS = 1_000_000_000


def rosbags_event_array(store, stamp_ns: int, frame_id: str, events: Events, width: int, height: int, seq: int = 0):
    T = store.types["builtin_interfaces/msg/Time"]
    E = store.types["dvs_msgs/msg/Event"]
    H = store.types["std_msgs/msg/Header"]
    evs = [
        E(x=int(x), y=int(y), ts=T(sec=int(t) // NS, nanosec=int(t) % NS), polarity=bool(p > 0))
        for t, x, y, p in zip(events.t_ns, events.x, events.y, events.p, strict=True)
    ]
    stamp = T(sec=stamp_ns // NS, nanosec=stamp_ns % NS)
    header = H(seq=seq, stamp=stamp, frame_id=frame_id) if "seq" in H.__dataclass_fields__ else H(stamp=stamp, frame_id=frame_id)
    return store.types["dvs_msgs/msg/EventArray"](header=header, height=height, width=width, events=evs)


@st.composite
def event_messages(draw):
    n = draw(st.integers(0, 40))
    t = np.array(draw(st.lists(st.integers(0, 2**31 * NS - 1), min_size=n, max_size=n)), dtype=np.int64)
    x = np.array(draw(st.lists(st.integers(0, 65535), min_size=n, max_size=n)), dtype=np.uint16)
    y = np.array(draw(st.lists(st.integers(0, 65535), min_size=n, max_size=n)), dtype=np.uint16)
    p = np.array(draw(st.lists(st.sampled_from([-1, 1]), min_size=n, max_size=n)), dtype=np.int8)
    frame_id = draw(st.text(st.characters(min_codepoint=33, max_codepoint=0x2FF), max_size=11))
    stamp = draw(st.integers(0, 2**31 * NS - 1))
    width, height = draw(st.integers(0, 4096)), draw(st.integers(0, 4096))
    return stamp, frame_id, Events(t, x, y, p), width, height


def assert_events_equal(a: Events, b: Events) -> None:
    for name in ("t_ns", "x", "y", "p"):
        got, want = getattr(a, name), getattr(b, name)
        assert got.dtype == want.dtype, name
        np.testing.assert_array_equal(got, want, err_msg=name)


@settings(max_examples=150, deadline=None)
@given(event_messages())
def test_cdr_equals_rosbags(msg):
    stamp, frame_id, events, width, height = msg
    reference = bytes(TS2.serialize_cdr(rosbags_event_array(TS2, stamp, frame_id, events, width, height), "dvs_msgs/msg/EventArray"))
    assert event_codecs.encode_event_array(stamp, frame_id, height, width, events, cdr=True) == reference
    head, decoded = event_codecs.decode_event_array(reference, cdr=True)
    assert (head.stamp_ns, head.frame_id, head.width, head.height, head.count) == (stamp, frame_id, width, height, len(events))
    assert_events_equal(decoded, events)


@settings(max_examples=150, deadline=None)
@given(event_messages(), st.integers(0, 2**32 - 1))
def test_ros1_equals_rosbags(msg, seq):
    stamp, frame_id, events, width, height = msg
    ref_msg = rosbags_event_array(TS1, stamp, frame_id, events, width, height, seq)
    reference = bytes(TS1.serialize_ros1(ref_msg, "dvs_msgs/msg/EventArray"))
    assert event_codecs.encode_event_array(stamp, frame_id, height, width, events, cdr=False, seq=seq) == reference
    head, decoded = event_codecs.decode_event_array(reference, cdr=False)
    assert (head.stamp_ns, head.frame_id, head.count) == (stamp, frame_id, len(events))
    assert_events_equal(decoded, events)


def test_big_endian_cdr_decodes():
    events = Events(np.array([5, 7 * NS + 3]), np.array([1, 2], np.uint16), np.array([3, 4], np.uint16), np.array([1, -1], np.int8))
    little = bytearray(event_codecs.encode_event_array(11, "cam", 9, 8, events, cdr=True))
    # Re-encode by hand as big endian: swap every field at its known offset.
    import struct

    big = bytearray(little)
    big[1] = 0
    for off, fmt in [(4, "i"), (8, "I"), (12, "I")]:
        struct.pack_into(">" + fmt, big, off, struct.unpack_from("<" + fmt, little, off)[0])
    _, head = event_codecs.event_array_header(bytes(little), True)
    for off in (head.offset - 12, head.offset - 8, head.offset - 4):
        struct.pack_into(">I", big, off, struct.unpack_from("<I", little, off)[0])
    base = head.offset
    for rel in ((0, 2, 4, 8), (14, 16, 20, 24)):
        for j, fmt in zip(rel, ("H", "H", "i", "I"), strict=True):
            struct.pack_into(">" + fmt, big, base + j, struct.unpack_from("<" + fmt, little, base + j)[0])
    head_b, decoded = event_codecs.decode_event_array(bytes(big), cdr=True)
    assert head_b.stamp_ns == 11 and head_b.width == 8 and head_b.height == 9
    assert_events_equal(decoded, events)


@pytest.mark.parametrize("cdr", [True, False])
def test_truncated_raises_decode_error(cdr):
    events = Events(np.arange(5, dtype=np.int64), np.zeros(5, np.uint16), np.zeros(5, np.uint16), np.ones(5, np.int8))
    raw = event_codecs.encode_event_array(1, "cam", 2, 2, events, cdr=cdr)
    for cut in (0, 3, 10, len(raw) - 1):
        with pytest.raises(DecodeError):
            event_codecs.decode_event_array(raw[:cut], cdr=cdr)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 65535), max_size=50), st.text(max_size=7), st.integers(0, 2**31 * NS - 1), st.booleans())
def test_labels_equal_rosbags(labels, frame_id, stamp, cdr):
    store = TS2 if cdr else TS1
    T, H = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    st_ = T(sec=stamp // NS, nanosec=stamp % NS)
    header = H(seq=0, stamp=st_, frame_id=frame_id) if not cdr else H(stamp=st_, frame_id=frame_id)
    arr = np.array(labels, dtype=np.uint16)
    msg = store.types["evproc_msgs/msg/EventLabels"](header=header, labels=arr)
    ref = bytes(store.serialize_cdr(msg, "evproc_msgs/msg/EventLabels") if cdr else store.serialize_ros1(msg, "evproc_msgs/msg/EventLabels"))
    assert event_codecs.encode_labels(stamp, frame_id, arr, cdr) == ref
    got_stamp, got_frame, got = event_codecs.decode_labels(ref, cdr)
    assert (got_stamp, got_frame) == (stamp, frame_id)
    np.testing.assert_array_equal(got, arr)


def _base_message(cdr: bool) -> bytes:
    n = 5
    ev = Events(np.arange(n, dtype=np.int64) * 1000 + NS, np.arange(n, dtype=np.uint16), np.arange(n, dtype=np.uint16), np.ones(n, np.int8))
    return event_codecs.encode_event_array(123, "cam", 2, 3, ev, cdr)


@settings(max_examples=400, deadline=None)
@given(st.booleans(), st.data())
def test_corrupted_messages_decode_like_rosbags_or_raise(cdr, data):
    """Mutated and cut messages: either exactly rosbags' result, or an `EvprocError` — nothing else."""
    from evproc.errors import EvprocError

    raw = bytearray(_base_message(cdr))
    for _ in range(data.draw(st.integers(0, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw) + 3))
    raw = bytes(raw[:cut]) + b"\0" * max(0, cut - len(raw))
    store = TS2 if cdr else TS1
    try:
        head, ours = event_codecs.decode_event_array(raw, cdr)
    except EvprocError:
        return
    ref = store.deserialize_cdr(raw, "dvs_msgs/msg/EventArray") if cdr else store.deserialize_ros1(raw, "dvs_msgs/msg/EventArray")
    assert (head.frame_id, head.count, head.width, head.height) == (ref.header.frame_id, len(ref.events), ref.width, ref.height)
    want = [(e.x, e.y, e.ts.sec * NS + e.ts.nanosec, 1 if e.polarity else -1) for e in ref.events]
    assert list(zip(ours.x.tolist(), ours.y.tolist(), ours.t_ns.tolist(), ours.p.tolist(), strict=True)) == want


@settings(max_examples=60, deadline=None)
@given(st.lists(event_messages(), min_size=1, max_size=6), st.booleans(), st.integers(0, 6))
def test_many_messages_at_once_equal_one_by_one(msgs, cdr, bad_at):
    """`decode_event_arrays` = `decode_event_array` on each, to the bit, with empty messages and a
    truncated one (None: decoded alone, it raises) among them."""
    raws = [event_codecs.encode_event_array(s, f, h, w, ev, cdr=cdr) for s, f, ev, w, h in msgs]
    if bad_at < len(raws):
        raws[bad_at] = raws[bad_at][:6]
    decoded, joint = event_codecs.decode_event_arrays([memoryview(r) for r in raws], cdr)
    assert len(decoded) == len(raws)
    parts = []
    for raw, got in zip(raws, decoded, strict=True):
        try:
            head, events = event_codecs.decode_event_array(raw, cdr)
        except DecodeError:
            assert got is None
            continue
        assert got is not None and got[0].stamp_ns == head.stamp_ns and got[0].count == head.count
        for name in ("t_ns", "x", "y", "p"):
            a, b = getattr(got[1], name), getattr(events, name)
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
        parts.append(events)
    assert_events_equal(joint, Events.concat(parts))


def test_many_messages_of_two_byte_orders():
    events = Events(np.array([5, 7 * NS + 3]), np.array([1, 2], np.uint16), np.array([3, 4], np.uint16), np.array([1, -1], np.int8))
    little = event_codecs.encode_event_array(11, "cam", 9, 8, events, cdr=True)
    other = bytearray(little)
    other[1] = 0  # big endian from here on: a garbled message, not decoded with the others
    decoded, joint = event_codecs.decode_event_arrays([little, bytes(other), little], True)
    assert decoded[1] is None and len(joint) == 4
    assert_events_equal(decoded[2][1], events)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**31 * NS - 1), st.text(max_size=7),
                          st.lists(st.integers(0, 65535), max_size=30)), min_size=1, max_size=6),
       st.booleans(), st.integers(0, 6))
def test_many_labels_messages_at_once_equal_one_by_one(msgs, cdr, bad_at):
    raws = [event_codecs.encode_labels(s, f, np.array(lab, np.uint16), cdr) for s, f, lab in msgs]
    if bad_at < len(raws):
        raws[bad_at] = raws[bad_at][:5]  # truncated: None, decoded alone it raises
    got = event_codecs.decode_labels_many([memoryview(r) for r in raws], cdr)
    for raw, g in zip(raws, got, strict=True):
        try:
            stamp, frame_id, labels = event_codecs.decode_labels(raw, cdr)
        except DecodeError:
            assert g is None
            continue
        assert g is not None and (g[0], g[1]) == (stamp, frame_id)
        assert g[2].dtype == np.uint16 and np.array_equal(g[2], labels)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**31 * NS - 1), st.sampled_from(["cam", "cam", "cam", "", "dvs_optical_frame", "é"]),
                          st.integers(0, 5), st.integers(0, 2**32 - 1)), min_size=1, max_size=12),
       st.booleans())
def test_headers_of_a_topic_equal_parsing_each(msgs, cdr):
    """`Headers.parse` (a message with the frame id bytes of the last one parsed in full is read
    at its offsets) gives what `parse_header_cdr` / `parse_header_ros1` give on each message, with
    cut, garbled and big-endian messages and (ROS 1) changing seqs among them."""
    raws = []
    for stamp, frame_id, damage, seq in msgs:
        raw = bytearray(event_codecs.encode_labels(stamp, frame_id, np.arange(3, dtype=np.uint16), cdr, seq=seq))
        if damage == 1:
            raw = raw[: 12 + len(frame_id.encode()) // 2]  # cut in the frame id
        elif damage == 2 and cdr:
            raw[1] = 0  # big endian: the stamp reads otherwise, the frame id length too
        elif damage == 3 and len(frame_id):
            raw[16] ^= 0x20  # another frame id of the same length
        elif damage == 4 and cdr:
            raw[16 + len(frame_id.encode())] = 0x41  # no terminating NUL
        raws.append(memoryview(bytes(raw)))
    headers = event_codecs.Headers(cdr)
    for raw in raws:
        try:
            want = event_codecs.parse_header_cdr(raw) if cdr else ("<", *event_codecs.parse_header_ros1(raw))
        except DecodeError as exc:
            with pytest.raises(DecodeError, match=re.escape(str(exc))):
                headers.parse(raw)
            continue
        assert headers.parse(raw) == want
