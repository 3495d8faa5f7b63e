"""Decode benchmark: `dvs_msgs/EventArray` of 15,000 events, numpy codec vs rosbags' deserialiser.

Both run in the same process on the same bytes, so the ratio holds on a noisy machine. Also the
whole read path (MCAP file → reader → time-sorted `EventChunk`s).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from evproc.bench import BenchRow, best_seconds
from evproc.io import event_codecs
from evproc.io.typestore import ros1_typestore, ros2_typestore
from evproc.types import Events

EVENTS_PER_MESSAGE = 15_000


def _events(n: int, seed: int = 0) -> Events:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(1_700_000_000 * 10**9, 1_700_000_000 * 10**9 + 10**7, n)).astype(np.int64)
    return Events(
        t, rng.integers(0, 240, n).astype(np.uint16), rng.integers(0, 180, n).astype(np.uint16),
        np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8),
    )  # fmt: skip


def run(quick: bool = False) -> list[BenchRow]:
    n = EVENTS_PER_MESSAGE
    events = _events(n)
    budget = 0.3 if quick else 1.5
    rows = []
    for cdr, store, label in ((True, ros2_typestore(), "CDR"), (False, ros1_typestore(), "ROS 1")):
        raw = event_codecs.encode_event_array(1, "cam", 180, 240, events, cdr)
        ours = n / best_seconds(lambda raw=raw, cdr=cdr: event_codecs.decode_event_array(raw, cdr), budget)
        deser = store.deserialize_cdr if cdr else store.deserialize_ros1
        ref = n / best_seconds(lambda raw=raw, deser=deser: deser(raw, "dvs_msgs/msg/EventArray"), budget)
        rows.append(
            BenchRow(
                "decode", f"dvs_msgs/EventArray {label}, 15k events/msg", ours, "ev/s",
                reference=f"rosbags deserialize ({ref / 1e6:.2f} Mev/s)", ratio=ours / ref,
                target=">= 20 Mev/s and >= 25x rosbags", paper="generic deserialiser 0.3-0.9 Mev/s (SPEC §2)",
            )  # fmt: skip
        )
    rows.append(_read_path(events, budget))
    return rows


def _read_path(events: Events, budget: float) -> BenchRow:
    from evproc.io.reader import open_log
    from evproc.io.writer import LogWriter

    messages_n = 20
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with LogWriter(path, "mcap") as w:
            for k in range(messages_n):
                w.write_events("/dvs/events", k + 1, "cam", 240, 180, events)

        with open_log(path) as log:

            def read() -> None:
                for _ in log.iter_streams(["events"]):
                    pass

            rate = messages_n * len(events) / best_seconds(read, budget)
    return BenchRow("decode", "MCAP (zstd) raw messages -> reader -> EventChunk", rate, "ev/s", target=">= 20 Mev/s")
