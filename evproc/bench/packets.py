"""Decode speed of the driver packet encodings (`evproc.io.packet_codecs`), per encoding.

Measured from the log's raw serialised messages (EventPacket parse + decode to `Events` and
`Triggers` on the log clock): evt3 and libcaer_cmp on the shared real recordings
(../shared/data/event_camera_py, skipped if absent); libcaer, mono and trigger on synthetic packets
(no shared recording). The `evt3` package's bare `Decoder.feed` on the same evt3 bytes is measured in
the same process as the reference (ratio), so the figures can be judged on a loaded machine.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from evproc.bench import BenchRow, best_seconds
from evproc.io.packet_codecs import PacketDecoder, parse_event_packet

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "event_camera_py"
TOPIC = "/event_camera/events"
TARGET = ">= 20 Mev/s"
BATCH = 64
"""Messages per `decode_batch` call in the batched figures."""


def _raws(path: Path) -> tuple[list[bytes], bool] | None:
    if not path.exists():
        return None
    from evproc.io.reader import open_log

    with open_log(path) as log:
        return [bytes(raw) for _t, _ts, raw in log._backend.messages([TOPIC])], log.cdr


def _per_message(raws: list[bytes], cdr: bool) -> int:
    dec = None
    n = 0
    for raw in raws:
        m = parse_event_packet(raw, cdr)
        if dec is None:
            dec = PacketDecoder(m.encoding, m.width, m.height)
        ev, tr = dec.decode(m.events, m.time_base, m.stamp_ns, m.is_bigendian)
        n += len(ev) + len(tr)
    return n


def _batched(raws: list[bytes], cdr: bool) -> int:
    dec = None
    n = 0
    for i in range(0, len(raws), BATCH):
        msgs = [parse_event_packet(r, cdr) for r in raws[i : i + BATCH]]
        if dec is None:
            dec = PacketDecoder(msgs[0].encoding, msgs[0].width, msgs[0].height)
        for ev, tr in dec.decode_batch([(m.events, m.time_base, m.stamp_ns, m.is_bigendian) for m in msgs]):
            n += len(ev) + len(tr)
    return n


def _evt3_feed(raws: list[bytes], cdr: bool) -> Callable[[], object]:
    import evt3

    payloads = [bytes(parse_event_packet(r, cdr).events) for r in raws]

    def run() -> None:
        dec = evt3.Decoder(sensor_width=640, sensor_height=480)
        for b in payloads:
            dec.feed(b)

    return run


def _synthetic(encoding: str, messages: int = 50, per_message: int = 20_000, seed: int = 0) -> list[bytes]:
    """Serialised ROS 1 EventPacket messages of synthetic libcaer / mono / trigger payloads."""
    from evproc.io.typestore import shared_ros1_typestore

    store = shared_ros1_typestore()
    cls = store.types["event_camera_msgs/msg/EventPacket"]
    header_cls, time_cls = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    rng = np.random.default_rng(seed)
    out = []
    for k in range(messages):
        x = rng.integers(0, 640, per_message).astype(np.uint64)
        y = rng.integers(0, 480, per_message).astype(np.uint64)
        p = rng.integers(0, 2, per_message).astype(np.uint64)
        dt = np.sort(rng.integers(0, 1_000_000, per_message)).astype(np.uint64)
        if encoding == "libcaer":
            rec = np.zeros(per_message, dtype=[("data", "<u4"), ("ts", "<i4")])
            rec["data"] = ((x << 17) | (y << 2) | (p << 1) | 1).astype(np.uint32)
            rec["ts"] = (dt // 1000 + k * 1000).astype(np.int32)
            payload = rec.tobytes()
        else:
            payload = ((p << 63) | (y << 48) | (x << 32) | dt).astype("<u8").tobytes()
        stamp = 1_700_000_000 + k // 1000
        msg = cls(
            header_cls(k, time_cls(stamp, (k % 1000) * 1_000_000), "cam"), 480, 640, k, 10**18 + k * 10**6,
            encoding, False, np.frombuffer(payload, np.uint8),
        )  # fmt: skip
        out.append(bytes(store.serialize_ros1(msg, "event_camera_msgs/msg/EventPacket")))
    return out


def run(quick: bool = False) -> list[BenchRow]:
    budget = 0.3 if quick else 1.5
    rows: list[BenchRow] = []
    evt3_ref = None
    bag1 = _raws(DATA / "test_events_1.bag")
    if bag1 is not None:
        raws, cdr = bag1
        n = _per_message(raws, cdr)
        feed = best_seconds(_evt3_feed(raws, cdr), budget)
        evt3_ref = n / feed
        # the reader decodes packets 64 messages per call on every pass; single calls for comparison
        for label, func, target in (("64 messages per call (the reader)", _batched, TARGET),
                                    ("one message per call (not used by the reader)", _per_message, None)):
            rate = n / best_seconds(lambda func=func: func(raws, cdr), budget)
            rows.append(BenchRow(
                "packets", f"evt3 {label}: test_events_1.bag raw messages -> Events+Triggers", rate, "ev/s",
                reference=f"evt3 package Decoder.feed alone ({evt3_ref / 1e6:.1f} Mev/s)", ratio=rate / evt3_ref,
                target=target, paper="evt3 package alone about 45-50 Mev/s (issue 9)",
            ))  # fmt: skip
    bag2 = _raws(DATA / "test_events_2")
    if bag2 is not None:
        raws, cdr = bag2
        n = _per_message(raws, cdr)
        rate = n / best_seconds(lambda: _per_message(raws, cdr), budget)
        rows.append(BenchRow(
            "packets", "libcaer_cmp: test_events_2 raw messages -> Events", rate, "ev/s",
            reference=None if evt3_ref is None else f"evt3 package alone ({evt3_ref / 1e6:.1f} Mev/s)",
            ratio=None if evt3_ref is None else rate / evt3_ref, target=TARGET,
        ))  # fmt: skip
    for encoding in ("libcaer", "mono", "trigger"):
        raws = _synthetic(encoding, messages=10 if quick else 50)
        n = _per_message(raws, False)
        rate = n / best_seconds(lambda raws=raws: _per_message(raws, False), budget)
        rows.append(BenchRow(
            "packets", f"{encoding} (synthetic, 20k/msg): raw messages -> {'Triggers' if encoding == 'trigger' else 'Events'}",
            rate, "ev/s", target=TARGET,
        ))  # fmt: skip
    return rows


if __name__ == "__main__":  # pragma: no cover
    for row in run(quick=False):
        ratio = f"  ratio {row.ratio:.2f}" if row.ratio else ""
        print(f"{row.name}: {row.value / 1e6:.1f} Mev/s{ratio}  ({row.reference or ''})")
