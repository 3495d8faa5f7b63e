"""Driver packet decoders (`evproc.io.packet_codecs`).

Real recordings (../shared/data/event_camera_py, skipped if absent): evt3 and libcaer_cmp against
upstream's own test numbers (counts and its time checksum `sum_time`) and, for evt3, event for event
against the `evt3` package decoding the whole stream at once. `libcaer`, `mono` and `trigger` have
no shared recording: they are tested on synthetic packets from the small encoders below only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evproc.io.errors import DecodeError
from evproc.io.packet_codecs import EVT3_WRAP_NS, PacketDecoder, Triggers, parse_event_packet

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "event_camera_py"
BAG1 = DATA / "test_events_1.bag"  # ROS 1, evt3, 640x480
BAG2 = DATA / "test_events_2"  # ROS 2 MCAP, libcaer_cmp, 346x260
TOPIC = "/event_camera/events"


def _raw_messages(path: Path) -> tuple[list[bytes], bool]:
    from evproc.io.reader import open_log

    with open_log(path) as log:
        return [raw for _t, _ts, raw in log._backend.messages([TOPIC])], log.cdr


@pytest.fixture(scope="module")
def bag1():
    if not BAG1.exists():
        pytest.skip("shared recording test_events_1.bag not present")
    raws, cdr = _raw_messages(BAG1)
    return [parse_event_packet(r, cdr) for r in raws]


@pytest.fixture(scope="module")
def bag2():
    if not BAG2.exists():
        pytest.skip("shared recording test_events_2 not present")
    raws, cdr = _raw_messages(BAG2)
    return [parse_event_packet(r, cdr) for r in raws]


def _decode_all(msgs, **kw):
    m0 = msgs[0]
    dec = PacketDecoder(m0.encoding, m0.width, m0.height, **kw)
    out = [dec.decode(m.events, m.time_base, m.stamp_ns, m.is_bigendian) for m in msgs]
    events = [e for e, _ in out]
    triggers = Triggers.concat([t for _, t in out if len(t)])
    ev_t = np.concatenate([e.t_ns for e in events])
    return dec, events, triggers, ev_t


# -- real recordings ------------------------------------------------------------------------------
def test_parse_event_packet_matches_rosbags():
    from evproc.io.reader import open_log

    for path in (BAG1, BAG2):
        if not path.exists():
            pytest.skip("shared recordings not present")
        with open_log(path) as log:
            for k, (_t, _ts, raw) in enumerate(log._backend.messages([TOPIC])):
                if k % 10:
                    continue
                ours, ref = parse_event_packet(raw, log.cdr), log.deserialize(TOPIC, raw)
                assert ours.stamp_ns == ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec
                assert (ours.frame_id, ours.height, ours.width, ours.seq) == (
                    ref.header.frame_id, ref.height, ref.width, ref.seq,
                )  # fmt: skip
                assert (ours.time_base, ours.encoding, ours.is_bigendian) == (ref.time_base, ref.encoding, ref.is_bigendian)
                assert bytes(ours.events) == ref.events.tobytes()


def test_evt3_recording_reproduces_upstream(bag1):
    assert {m.encoding for m in bag1} == {"evt3"} and (bag1[0].width, bag1[0].height) == (640, 480)
    dec, events, triggers, t = _decode_all(bag1)
    p = np.concatenate([e.p for e in events])
    assert (int(np.sum(p < 0)), int(np.sum(p > 0))) == (218_291, 125_183)  # upstream OFF, ON
    # 4,157 trigger words: upstream's counter calls edge 0 "rising" (2,078) and never checks the
    # other count (its check_count asserts the rising count twice); there are 2,079 of edge 1
    assert (int(np.sum(triggers.polarity < 0)), int(np.sum(triggers.polarity > 0))) == (2078, 2079)
    assert set(triggers.id.tolist()) == {6}
    # upstream's sum_time: all event and trigger times in sensor µs
    assert (int(((t - dec.offset_ns) // 1000).sum()) + int(((triggers.t_ns - dec.offset_ns) // 1000).sum())) == 2_885_601_049_874
    # log clock: one offset = first header stamp - first sensor time; µs spacing kept
    assert dec.clock == "header" and dec.clock_jumps == 0
    assert dec.first_sensor_time_ns == 7_139_840_000  # the first trigger precedes the first event
    assert dec.offset_ns == bag1[0].stamp_ns - 7_139_840_000
    assert int(t[0]) - dec.offset_ns == 7_139_845_000  # upstream's "first sensor time" of events
    assert all(np.all(np.diff(e.t_ns) >= 0) for e in events)
    assert dec.dropped_out_of_bounds == 0


def test_evt3_equals_evt3_package_event_for_event(bag1, tmp_path):
    evt3 = pytest.importorskip("evt3")
    stream = tmp_path / "stream.raw"  # the whole stream at once, the package's own trigger decoding
    stream.write_bytes(b"".join(bytes(m.events) for m in bag1))
    ref, ref_tr = evt3.decode_file_with_triggers(str(stream))
    dec, events, triggers, t = _decode_all(bag1)
    assert np.array_equal(t - dec.offset_ns, ref.t.astype(np.int64) * 1000)
    assert np.array_equal(np.concatenate([e.x for e in events]), ref.x)
    assert np.array_equal(np.concatenate([e.y for e in events]), ref.y)
    assert np.array_equal(np.concatenate([e.p for e in events]), ref.p.astype(np.int8) * 2 - 1)
    assert np.array_equal(triggers.t_ns - dec.offset_ns, np.asarray(ref_tr.timestamp, np.int64) * 1000)
    assert np.array_equal(triggers.id, np.asarray(ref_tr.id))
    assert np.array_equal(triggers.polarity, np.asarray(ref_tr.value, np.int8) * 2 - 1)


@pytest.mark.parametrize("batch", [2, 7, 100])
def test_evt3_batch_equals_sequential(bag1, batch):
    msgs = bag1[:200]
    seq = PacketDecoder("evt3", 640, 480)
    expected = [seq.decode(m.events, m.time_base, m.stamp_ns, m.is_bigendian) for m in msgs]
    bat = PacketDecoder("evt3", 640, 480)
    got = []
    for i in range(0, len(msgs), batch):
        got += bat.decode_batch([(m.events, m.time_base, m.stamp_ns, m.is_bigendian) for m in msgs[i : i + batch]])
    assert len(got) == len(expected)
    for (e1, t1), (e2, t2) in zip(expected, got, strict=True):
        for name in ("t_ns", "x", "y", "p"):
            a, b = getattr(e1, name), getattr(e2, name)
            assert a.dtype == b.dtype and np.array_equal(a, b)
        for name in ("t_ns", "id", "polarity"):
            assert np.array_equal(getattr(t1, name), getattr(t2, name))
    assert bat.offset_ns == seq.offset_ns


def test_libcaer_cmp_recording_reproduces_upstream(bag2):
    assert {m.encoding for m in bag2} == {"libcaer_cmp"} and (bag2[0].width, bag2[0].height) == (346, 260)
    dec, events, triggers, t = _decode_all(bag2)
    p = np.concatenate([e.p for e in events])
    assert (int(np.sum(p < 0)), int(np.sum(p > 0))) == (360_223, 211_043)
    assert len(triggers) == 0
    assert dec.first_sensor_time_ns == 1_744_227_144_732_712_000
    # upstream's sum_time: event times in µs after the first packet's time_base
    assert int(((t - bag2[0].time_base) // 1000).sum()) == 335_555_680_277
    # the sensor time is ROS time already (the driver's IMU clock): offset 0
    assert dec.clock == "sensor" and dec.offset_ns == 0
    x, y = np.concatenate([e.x for e in events]), np.concatenate([e.y for e in events])
    assert int(x.max()) < 346 and int(y.max()) < 260
    assert all(np.all(np.diff(e.t_ns) >= 0) for e in events)


def test_libcaer_cmp_header_clock_option(bag2):
    dec, _events, _tr, t = _decode_all(bag2[:3], clock="header")
    assert dec.offset_ns == bag2[0].stamp_ns - bag2[0].time_base
    assert int(t[0]) == bag2[0].stamp_ns


# -- synthetic encoders (tests only) ----------------------------------------------------------------
def evt3_words(t_us, x, y, p, triggers=(), vectors=False) -> np.ndarray:
    """EVT 3.0 words for events (and `(t_us, id, edge)` triggers): per time, TIME_HIGH words for
    every 4096 µs step since the last (as a sensor emits them; 24-bit wrap), TIME_LOW, triggers,
    then per (y, polarity) ADDR_Y and ADDR_X words, or VECT_BASE_X + VECT_12 for 2+ events within
    12 columns when `vectors`."""
    by_time: dict[int, list] = {}
    for tv, xv, yv, pv in zip(t_us, x, y, p, strict=True):
        by_time.setdefault(int(tv), []).append((int(yv), int(pv), int(xv)))
    trig_at: dict[int, list] = {}
    for tv, i, e in triggers:
        trig_at.setdefault(int(tv), []).append((int(i), int(e)))
    words, high, cur_y = [], None, None
    for tv in sorted(set(by_time) | set(trig_at)):
        steps = tv >> 12
        if high is None:
            words.append(0x8000 | (steps & 0xFFF))
        else:
            words += [0x8000 | (s & 0xFFF) for s in range(high + 1, steps + 1)]
        high = steps
        words.append(0x6000 | (tv & 0xFFF))
        words += [0xA000 | (i << 8) | e for i, e in trig_at.get(tv, [])]
        evs = sorted(set(by_time.get(tv, [])))
        k = 0
        while k < len(evs):
            yv, pv, xv = evs[k]
            if yv != cur_y:
                words.append(yv)
                cur_y = yv
            window = [e for e in evs[k:] if e[0] == yv and e[1] == pv and e[2] < xv + 12]
            if vectors and len(window) > 1:
                words.append(0x3000 | (pv << 11) | xv)
                words.append(0x4000 | sum(1 << (e[2] - xv) for e in window))
                k += len(window)
            else:
                words.append(0x2000 | (pv << 11) | xv)
                k += 1
    return np.array(words, dtype="<u2")


def _events(n, width, height, t0_us, span_us, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(t0_us, t0_us + span_us, n))
    return t, rng.integers(0, width, n), rng.integers(0, height, n), rng.integers(0, 2, n)


def _split(words: np.ndarray, parts: int, seed=1) -> list[bytes]:
    raw = words.tobytes()
    cuts = np.sort(np.random.default_rng(seed).choice(np.arange(1, len(raw)), parts - 1, replace=False))
    return [raw[a:b] for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(raw)], strict=True)]


def test_evt3_synthetic_wraps_vectors_and_odd_splits():
    # 40 s of sensor time from 10 s: two 24-bit wraps (16.8 s) inside the stream
    t, x, y, p = _events(3000, 320, 240, 10_000_000, 40_000_000)
    t[1::3], y[1::3], p[1::3] = t[::3][:1000], y[::3][:1000], p[::3][:1000]  # same-row neighbours: vectors
    x[1::3] = np.minimum(x[::3][:1000] + 1 + np.arange(1000) % 10, 319)
    t, x, y, p = (a[np.unique(np.stack([t, x, y]), axis=1, return_index=True)[1]] for a in (t, x, y, p))
    trig = [(int(v), 3, k % 2) for k, v in enumerate(t[::50] + 1)]
    words = evt3_words(t, x, y, p, trig, vectors=True)
    assert np.any((words >> 12) == 4)
    packets = _split(words, 40)  # odd byte cuts: words split across packets
    stamp0 = 1_700_000_000 * 10**9
    starts = np.cumsum([0] + [len(pk) for pk in packets[:-1]]) / (2 * len(words))
    stamps = stamp0 + (starts * int(t[-1] - t[0]) * 1000).astype(np.int64)  # roughly the packets' times
    dec = PacketDecoder("evt3", 320, 240)
    out = [dec.decode(pk, 0, int(st), False) for pk, st in zip(packets, stamps, strict=True)]
    assert dec.clock_jumps == 0
    ev_t = np.concatenate([e.t_ns for e, _ in out]) - dec.offset_ns
    order = np.lexsort((x, y, p, t))  # compare as sets per time (vectors reorder within a time)
    got = np.lexsort((np.concatenate([e.x for e, _ in out]), np.concatenate([e.y for e, _ in out]),
                      np.concatenate([e.p for e, _ in out]) > 0, ev_t))  # fmt: skip
    assert len(ev_t) == len(t)
    assert np.array_equal(ev_t[got], t[order] * 1000)
    assert np.array_equal(np.concatenate([e.x for e, _ in out])[got], x[order])
    assert np.array_equal(np.concatenate([e.y for e, _ in out])[got], y[order])
    tr = Triggers.concat([tr for _, tr in out])
    assert np.array_equal(tr.t_ns - dec.offset_ns, np.array([v for v, _, _ in trig]) * 1000)
    assert set(tr.id.tolist()) == {3}
    assert np.array_equal(tr.polarity, np.array([1 if e else -1 for _, _, e in trig], np.int8))
    assert dec.offset_ns == stamp0 - int(t[0]) * 1000


def test_evt3_drops_out_of_bounds_and_skips_before_first_time_high():
    words = np.array([0x2005, 0xA100, 0x8001, 0x6002, 0x0000 | 10, 0x2000 | 639, 0x2000 | 700, 0x0000 | 500,
                      0x2000 | 5, 0xA101], dtype="<u2")  # fmt: skip
    dec = PacketDecoder("evt3", 640, 480)
    ev, tr = dec.decode(words.tobytes(), 0, 5_000_000, False)
    assert ev.x.tolist() == [639] and ev.y.tolist() == [10] and ev.p.tolist() == [-1]
    assert dec.dropped_out_of_bounds == 2
    assert len(tr) == 1 and tr.polarity.tolist() == [1] and tr.id.tolist() == [1]  # the first, before TIME_HIGH, is skipped
    assert int(tr.t_ns[0]) - dec.offset_ns == ((1 << 12) | 2) * 1000


def test_evt3_gap_longer_than_a_wrap_is_repaired_from_header_stamps():
    stamp0 = 1_700_000_000 * 10**9
    a = evt3_words([100, 200], [1, 2], [1, 1], [1, 1])
    gap_us = 20_000_000  # 20 s without data: one wrap missed by the 24-bit counter
    b = evt3_words([200 + gap_us], [3], [1], [0])
    dec = PacketDecoder("evt3", 64, 64)
    e1, _ = dec.decode(a.tobytes(), 0, stamp0, False)
    e2, _ = dec.decode(b.tobytes(), 0, stamp0 + (gap_us + 100) * 1000, False)
    assert int(e2.t_ns[0] - e1.t_ns[0]) == (gap_us + 100) * 1000
    assert dec.clock_jumps == 1


def test_stamps_that_do_not_advance_never_move_the_offset():
    dec = PacketDecoder("mono", 10, 10)
    for k in range(5):  # 10 s of sensor time, every header stamp the same
        dec.decode(_mono_words([0], [1], [1], [1]), k * 2_500_000_000, 10**18, False)
    assert dec.clock_jumps == 0 and dec.offset_ns == 10**18


def test_counter_reset_reanchors_offset_once():
    stamp0 = 10**18
    dec = PacketDecoder("mono", 10, 10)
    pk = _mono_words([0, 1000], [1, 2], [1, 1], [1, 0])
    e1, _ = dec.decode(pk, 5_000_000_000, stamp0, False)
    e2, _ = dec.decode(pk, 5_000_000_000 + 2000, stamp0 + 2000, False)  # normal: offset kept
    e3, _ = dec.decode(pk, 0, stamp0 + 4000, False)  # sensor counter reset to 0
    assert int(e2.t_ns[0] - e1.t_ns[0]) == 2000
    assert int(e3.t_ns[0]) == stamp0 + 4000 and dec.clock_jumps == 1


def libcaer_cmp_words(t_us: np.ndarray, x, y, p) -> np.ndarray:
    """libcaer_driver's compression (time-sorted events, t relative to time_base): a word stream
    with TIME_HIGH/TIME_LOW on change, ADDR_X on change, ADDR_Y for single events and VECT_BASE_Y +
    VECT_8 for several events of one x, polarity and 8-row block."""
    words, high, low, cur_x = [0x2000 | int(x[0])], 0, 0, int(x[0])
    k = 0
    n = len(t_us)
    while k < n:
        tk, xk, pk, block = int(t_us[k]), int(x[k]), int(p[k]), int(y[k]) & ~7
        j = k
        while j < n and int(t_us[j]) == tk and int(x[j]) == xk and int(p[j]) == pk and (int(y[j]) & ~7) == block:
            j += 1
        if (tk >> 12) != high:
            high = tk >> 12
            words.append(0x0000 | high)
        if (tk & 0xFFF) != low:
            low = tk & 0xFFF
            words.append(0x1000 | low)
        if xk != cur_x:
            cur_x = xk
            words.append(0x2000 | xk)
        ys = sorted({int(v) for v in y[k:j]})
        if len(ys) == 1:
            words.append(0x3000 | (pk << 11) | ys[0])
        else:
            words.append(0x4000 | (pk << 11) | block)
            words.append(0x5000 | sum(1 << (v - block) for v in ys))
        k = j
    return np.array(words, dtype="<u2")


def test_libcaer_cmp_synthetic_round_trip_with_vectors():
    rng = np.random.default_rng(3)
    n = 4000
    t = np.sort(rng.integers(0, 3_000_000, n))
    t[1::2] = t[::2][: len(t[1::2])]
    x = rng.integers(0, 40, n)
    x[1::2] = x[::2][: len(x[1::2])]
    y = rng.integers(0, 200, n)
    p = rng.integers(0, 2, n)
    p[1::2] = p[::2][: len(p[1::2])]
    # unique (t, x, y) keys, then the encoder's order: by time, x, polarity, y
    _, first = np.unique(np.stack([t, x, y]), axis=1, return_index=True)
    t, x, y, p = (a[np.sort(first)] for a in (t, x, y, p))
    order = np.lexsort((y, p, x, t))
    t, x, y, p = t[order], x[order], y[order], p[order]
    time_base = 1_744_000_000_000_000_000
    halves = [slice(0, len(t) // 2), slice(len(t) // 2, len(t))]
    dec = PacketDecoder("libcaer_cmp", 346, 260)
    got = []
    for h in halves:
        t0 = int(t[h][0])
        words = libcaer_cmp_words(t[h] - t0, x[h], y[h], p[h])
        got.append(dec.decode(words.tobytes(), time_base + t0 * 1000, time_base + t0 * 1000 + 5000, False)[0])
    ev = got[0].concat(got)
    assert np.any([(np.frombuffer(libcaer_cmp_words(t - t[0], x, y, p).tobytes(), "<u2") >> 12) == 5])
    assert np.array_equal(ev.t_ns, time_base + t * 1000)
    assert np.array_equal(ev.x, x) and np.array_equal(ev.y, y)
    assert np.array_equal(ev.p, np.where(p > 0, 1, -1).astype(np.int8))
    assert dec.offset_ns == 0


def test_libcaer_cmp_state_carries_across_packets():
    # packet 2 starts with VECT_8 and ADDR_Y words: x, base y and polarity come from packet 1
    p1 = np.array([0x2000 | 7, 0x4000 | (1 << 11) | 16], dtype="<u2")
    p2 = np.array([0x1000 | 5, 0x5000 | 0b101, 0x3000 | 3], dtype="<u2")
    dec = PacketDecoder("libcaer_cmp", 346, 260)
    e1, _ = dec.decode(p1.tobytes(), 10**18, 10**18, False)
    e2, _ = dec.decode(p2.tobytes(), 10**18 + 10**6, 10**18 + 10**6, False)
    assert len(e1) == 0
    assert e2.x.tolist() == [7, 7, 7] and e2.y.tolist() == [16, 18, 3] and e2.p.tolist() == [1, 1, -1]
    assert e2.t_ns.tolist() == [10**18 + 10**6 + 5000] * 3


def libcaer_bytes(ts_us, x, y, p) -> bytes:
    rec = np.zeros(len(ts_us), dtype=[("data", "<u4"), ("ts", "<i4")])
    rec["data"] = (np.asarray(x, np.uint32) << 17) | (np.asarray(y, np.uint32) << 2) | (np.asarray(p, np.uint32) << 1) | 1
    rec["ts"] = np.asarray(ts_us) & 0x7FFFFFFF
    return rec.tobytes()


def test_libcaer_synthetic_round_trip_with_wrap():
    ts = np.array([2**31 - 3, 2**31 - 1, 2**31 + 4, 2**31 + 9])  # the 31-bit µs counter wraps
    x, y, p = [1, 345, 0, 17], [0, 259, 5, 100], [1, 0, 0, 1]
    base = 1_744_000_000_000_000_000
    ev, tr = PacketDecoder("libcaer", 346, 260).decode(libcaer_bytes(ts, x, y, p), base, base, False)
    assert ev.t_ns.tolist() == [base + int(v) * 1000 for v in ts]
    assert ev.x.tolist() == x and ev.y.tolist() == y and ev.p.tolist() == [1, -1, -1, 1] and len(tr) == 0


def _mono_words(dt_ns, x, y, p, big=False) -> bytes:
    v = (np.asarray(p, np.uint64) << 63) | (np.asarray(y, np.uint64) << 48) | (np.asarray(x, np.uint64) << 32)
    v |= np.asarray(dt_ns, np.uint64)
    return v.astype(">u8" if big else "<u8").tobytes()


@pytest.mark.parametrize("big", [False, True])
def test_mono_and_trigger_synthetic_round_trip(big):
    dt, x, y, p = [0, 5, 2**32 - 1], [0, 1279, 3], [719, 0, 2], [1, 0, 1]
    base, stamp = 7_000_000_000, 1_700_000_000 * 10**9
    dec = PacketDecoder("mono", 1280, 720)
    ev, _ = dec.decode(_mono_words(dt, x, y, p, big), base, stamp, big)
    assert ev.t_ns.tolist() == [stamp + v for v in dt]  # offset = stamp - (time_base + dt[0])
    assert ev.x.tolist() == x and ev.y.tolist() == y and ev.p.tolist() == [1, -1, 1]
    trig = PacketDecoder("trigger", 0, 0)
    ev2, tr = trig.decode(_mono_words(dt, [0, 0, 0], [4, 4, 300], p, big), base, stamp, big)
    assert len(ev2) == 0 and tr.t_ns.tolist() == [stamp + v for v in dt]
    assert tr.id.tolist() == [4, 4, 300] and tr.polarity.tolist() == [1, -1, 1]


def test_unknown_encoding_and_truncated_message():
    with pytest.raises(DecodeError, match="unsupported event encoding"):
        PacketDecoder("evt2", 640, 480)
    with pytest.raises(DecodeError, match="truncated"):
        parse_event_packet(b"\x00\x01\x00\x00\x01\x02", True)


def test_wrap_constant():
    assert EVT3_WRAP_NS == 16_777_216_000


def test_libcaer_cmp_vectors_between_single_events_keep_word_order():
    # x=3: y 10 (ON); base y 20 OFF, VECT_8 0b1001 -> y 20, 23; y 11 (OFF); VECT_8 0b11 -> y 28, 29
    words = np.array([0x2000 | 3, 0x3000 | (1 << 11) | 10, 0x4000 | 20, 0x1000 | 7, 0x5000 | 0b1001,
                      0x3000 | 11, 0x5000 | 0b11], dtype="<u2")
    dec = PacketDecoder("libcaer_cmp", 346, 260)
    ev, _ = dec.decode(words.tobytes(), 10**18, 10**18, False)
    assert ev.y.tolist() == [10, 20, 23, 11, 28, 29]
    assert ev.p.tolist() == [1, -1, -1, -1, -1, -1] and ev.x.tolist() == [3] * 6
    assert ev.t_ns.tolist() == [10**18] + [10**18 + 7000] * 5
