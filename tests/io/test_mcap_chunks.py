"""`_IndexedMcap.messages` (our chunk reader) yields exactly what the `mcap` library's
`iter_messages(log_time_order=True)` yields: same messages, same order, same bytes."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from evproc.io.backends import DamageAtEnd, _IndexedMcap

TOPICS = ["/a", "/b", "/c", "/d"]


def _write(
    path: Path,
    times: list[tuple[str, int]],
    compression: CompressionType = CompressionType.ZSTD,
    chunk_size: int = 400,
    **kwargs: object,
) -> Path:
    """An MCAP file with the (topic, log time) messages in this order; payloads of varied sizes."""
    rng = random.Random(len(times))
    with path.open("wb") as fh:
        writer = Writer(fh, chunk_size=chunk_size, compression=compression, **kwargs)  # type: ignore[arg-type]
        writer.start("ros2", "test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        ids = {t: writer.register_channel(t, "cdr", schema) for t in TOPICS}
        for seq, (topic, t_ns) in enumerate(times):
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 90)))
            writer.add_message(ids[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        writer.finish()
    return path


def _library(path: Path, topics: list[str]) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as fh:
        reader = make_reader(fh)
        return [(c.topic, int(m.log_time), bytes(m.data)) for _s, c, m in reader.iter_messages(topics=topics, log_time_order=True)]


def _ours(path: Path, topics: list[str]) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as fh:
        return [(topic, t, bytes(data)) for topic, t, data in _IndexedMcap(path, fh).messages(topics)]


def _monotonic(n: int, seed: int) -> list[tuple[str, int]]:
    rng = random.Random(seed)
    t, out = 1_000, []
    for _ in range(n):
        t += rng.choice([0, 0, 1, 5, 1000])  # equal log times too
        out.append((rng.choice(TOPICS[:3]), t))  # /d has no messages
    return out


def _jumbled(n: int, seed: int) -> list[tuple[str, int]]:
    """Non-monotonic log times: chunk time ranges overlap, many equal times across chunks."""
    rng = random.Random(seed)
    return [(rng.choice(TOPICS), 1_000 + rng.randrange(0, n // 3) * 7) for _ in range(n)]


def _check(path: Path) -> None:
    for topics in (TOPICS, ["/a"], ["/b", "/d"], ["/d"], ["/nothing"]):
        expected = _library(path, topics)
        assert _ours(path, topics) == expected, topics
    assert _library(path, TOPICS)  # not vacuous


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_monotonic_chunks(tmp_path: Path, compression: CompressionType) -> None:
    path = _write(tmp_path / "m.mcap", _monotonic(600, 1), compression)
    with path.open("rb") as fh:
        assert len(make_reader(fh).get_summary().chunk_indexes) > 20  # type: ignore[union-attr]
    _check(path)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("seed", [2, 3])
def test_overlapping_chunks(tmp_path: Path, compression: CompressionType, seed: int) -> None:
    path = _write(tmp_path / "o.mcap", _jumbled(700, seed), compression)
    with path.open("rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.message_start_time)  # type: ignore[union-attr]
    assert any(b.message_start_time < a.message_end_time for a, b in zip(chunks, chunks[1:], strict=False))
    _check(path)


def test_one_big_chunk_and_equal_times(tmp_path: Path) -> None:
    times = [(TOPICS[i % 3], 5_000 - (i % 4)) for i in range(200)]
    _check(_write(tmp_path / "b.mcap", times, chunk_size=1 << 20))
    _check(_write(tmp_path / "s.mcap", times, chunk_size=1))  # one message a chunk


def test_chunks_without_message_indexes(tmp_path: Path) -> None:
    path = _write(tmp_path / "n.mcap", _jumbled(300, 5), index_types=IndexType.CHUNK)
    with path.open("rb") as fh:
        assert all(not c.message_index_offsets for c in make_reader(fh).get_summary().chunk_indexes)  # type: ignore[union-attr]
    _check(path)


def test_unchunked_file_uses_the_library(tmp_path: Path) -> None:
    _check(_write(tmp_path / "u.mcap", _jumbled(200, 6), use_chunking=False))


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_damaged_chunk_raises(tmp_path: Path, compression: CompressionType) -> None:
    path = _write(tmp_path / "d.mcap", _monotonic(400, 7), compression)
    with path.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes  # type: ignore[union-attr]
    target = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    body = target.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(target.compression) + 8
    data[body : body + 9] = b"\x05" + b"\xff" * 8  # garbled frame / a record overrunning the chunk
    path.write_bytes(bytes(data))
    got: list[tuple[str, int, bytes]] = []
    with path.open("rb") as fh, pytest.raises(Exception):  # noqa: B017 - any class: the reader records damage
        for message in _IndexedMcap(path, fh).messages(TOPICS):
            got.append(message)
    assert 0 < len(got) < 400


@pytest.mark.parametrize("crc", [True, False])
def test_a_chunk_that_parses_as_fewer_messages_is_damage(tmp_path: Path, crc: bool) -> None:
    """Uncompressed chunk whose first message record's opcode is zeroed: it parses as an unknown
    record. With its CRC the chunk is found damaged and skipped whole (its 5 messages), the others
    read; without one (a CRC of 0: not computed) it silently lacks a message, which the summary's
    counts show. Either is said once every readable message was given; the skipped chunk's lost
    messages are in `lost`, not said again (a pass over each topic said them once more)."""
    path = _write(tmp_path / "z.mcap", _monotonic(400, 9), CompressionType.NONE)
    with path.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes  # type: ignore[union-attr]
    target = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    head = target.chunk_start_offset + 9
    body = head + 8 + 8 + 8 + 4 + 4 + len(target.compression) + 8
    assert data[body] == 0x05
    data[body] = 0x00  # no longer a message record
    if not crc:
        data[head + 24: head + 28] = bytes(4)
    path.write_bytes(bytes(data))
    got: list[tuple[str, int, bytes]] = []
    with path.open("rb") as fh, pytest.raises(DamageAtEnd) as err:
        for message in _IndexedMcap(path, fh).messages(TOPICS):
            got.append(message)
    assert len(got) == (395 if crc else 399)  # all the others
    assert ("CRC mismatch" in str(err.value)) == crc and ("skipped 1 damaged chunk" in str(err.value)) == crc
    assert ("missing from their chunks" in str(err.value)) == (not crc)
    assert sum(err.value.lost.values()) == (5 if crc else 1)


def test_truncated_chunk_raises(tmp_path: Path) -> None:
    path = _write(tmp_path / "t.mcap", _monotonic(400, 8))
    with path.open("rb") as fh:
        source = _IndexedMcap(path, fh)
        source.size = source.summary.chunk_indexes[3].chunk_start_offset + 20  # as if the file ended there
        with pytest.raises(ValueError):
            list(source.messages(TOPICS))


def test_generic_decodes_do_not_pin_the_decompressed_chunk(tmp_path):
    """MCAP messages are views of their chunk; what the generic (rosbags) path keeps, such as the
    CameraInfo matrices, must own its memory rather than hold the whole chunk."""
    from evproc.io.reader import open_log
    from evproc.io.writer import LogWriter
    from evproc.types import CameraModel, ImuSample

    cam = CameraModel(240, 180, np.array([[200.0, 0, 120], [0, 200, 90], [0, 0, 1]]), np.zeros(5), "plumb_bob", "cam")
    path = tmp_path / "c.mcap"
    with LogWriter(path, "mcap") as wr:
        wr.write_camera_info("/dvs/camera_info", 1, cam)
        for k in range(2000):  # a chunk much larger than the CameraInfo
            wr.write_imu("/dvs/imu", ImuSample(10**9 + k * 10**6, "imu", np.ones(3), np.ones(3)))
    with open_log(path) as L:
        for a in (L.camera.K, L.camera.D):
            base = a
            while isinstance(base, np.ndarray) and base.base is not None:
                base = base.base
            owner = base.obj if isinstance(base, memoryview) else base
            assert (len(owner) if isinstance(owner, (bytes, bytearray)) else owner.nbytes) < 1000


def test_a_reopened_mcap_reads_through_its_own_handle_without_parsing_again(tmp_path):
    """`McapBackend.reopened` (a forked reader's): its own file handles, the same summaries, the
    same messages, the original's handles untouched."""
    from evproc.io.backends import open_backend
    from tests.synthetic_logs import make_content, write_with_evproc

    path = write_with_evproc(tmp_path / "log.mcap", "mcap", make_content(seed=3))
    backend = open_backend(path)
    twin = backend.reopened()
    assert twin is not None and twin._files[0] is not backend._files[0]
    assert twin._sources[0].summary is backend._sources[0].summary  # not parsed again
    topics = list(backend.topics)
    first = next(iter(backend.messages(topics)))
    assert [(t, n, bytes(d)) for t, n, d in twin.messages(topics)] == \
        [(t, n, bytes(d)) for t, n, d in backend.messages(topics)]
    assert first[0] in topics
    twin.close()
    assert not backend._files[0].closed
    backend.close()


def test_is_mcap_file_by_its_first_bytes(tmp_path):
    from evproc.io.backends import is_mcap_file
    from tests.synthetic_logs import make_content, write_with_evproc

    content = make_content(seed=4, messages_n=2)
    assert is_mcap_file(write_with_evproc(tmp_path / "a.mcap", "mcap", content))
    assert not is_mcap_file(write_with_evproc(tmp_path / "a.bag", "rosbag1", content))
    assert not is_mcap_file(tmp_path / "missing.mcap") and not is_mcap_file(tmp_path)


def _summary_fields(s) -> tuple:
    """What of a summary (ours or the `mcap` library's) the reader uses, as plain values."""
    index = ("message_start_time", "message_end_time", "chunk_start_offset", "chunk_length", "message_index_offsets",
             "message_index_length", "compression", "compressed_size", "uncompressed_size")
    stats = ("message_count", "schema_count", "channel_count", "attachment_count", "metadata_count", "chunk_count",
             "message_start_time", "message_end_time", "channel_message_counts")
    return ({k: (v.name, v.encoding, bytes(v.data)) for k, v in s.schemas.items()},
            {k: (v.schema_id, v.topic, v.message_encoding, dict(v.metadata)) for k, v in s.channels.items()},
            [tuple(getattr(c, n) for n in index) for c in s.chunk_indexes],
            None if s.statistics is None else tuple(getattr(s.statistics, n) for n in stats))


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_summary_read_with_struct_equals_the_library_s(tmp_path, compression):
    """`read_mcap_summary` (used instead of the `mcap` library's reader, whose import and parse
    took ~40 ms) gives the library's schemas, channels (with metadata), chunk indexes and
    statistics; the message reader on it gives the library's messages."""
    from evproc.io.backends import read_mcap_summary

    path = _write(tmp_path / "s.mcap", _monotonic(300, 5), compression=compression, chunk_size=300)
    with path.open("rb") as fh:
        ours = read_mcap_summary(fh)
        fh.seek(0)
        theirs = make_reader(fh).get_summary()
    assert ours is not None and len(ours.chunk_indexes) > 5
    assert _summary_fields(ours) == _summary_fields(theirs)
    assert _ours(path, TOPICS) == _library(path, TOPICS)
    # channel metadata (ROS 2 writers record the QoS profiles there)
    path = tmp_path / "m.mcap"
    with path.open("wb") as fh:
        writer = Writer(fh, compression=compression)
        writer.start("ros2", "test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        writer.register_channel("/a", "cdr", schema, metadata={"offered_qos_profiles": "- history: 3", "é": ""})
        writer.finish()
    with path.open("rb") as fh:
        ours = read_mcap_summary(fh)
        fh.seek(0)
        theirs = make_reader(fh).get_summary()
    assert ours is not None and ours.channels[next(iter(ours.channels))].metadata["é"] == ""
    assert _summary_fields(ours) == _summary_fields(theirs)


def test_summary_read_with_struct_leaves_what_is_not_plain_to_the_library(tmp_path):
    """A file without a summary section is None; a damaged footer, summary or leading magic is
    not read by `read_mcap_summary` (`NotPlainSummary`: the library reads it and says what is wrong),
    and a record cut short or grown is not either."""
    import struct

    from evproc.io.backends import NotPlainSummary, read_mcap_summary

    path = _write(tmp_path / "s.mcap", _monotonic(100, 6))
    good = path.read_bytes()
    with path.open("rb") as fh:
        assert read_mcap_summary(fh) is not None
    none = tmp_path / "none.mcap"
    with none.open("wb") as fh:
        writer = Writer(fh, index_types=IndexType.NONE, use_summary_offsets=False, repeat_channels=False,
                        repeat_schemas=False, use_statistics=False, use_chunking=False)
        writer.start("ros2", "test")
        writer.finish()
    with none.open("rb") as fh:
        assert read_mcap_summary(fh) is None  # (its footer's summary start is 0)
    footer_at = len(good) - 8 - 29
    start = struct.unpack_from("<Q", good, footer_at + 9)[0]
    damaged = {
        "magic": b"X" + good[1:],
        "footer opcode": good[:footer_at] + b"\x07" + good[footer_at + 1:],
        "summary start past the footer": good[:footer_at + 9] + struct.pack("<Q", footer_at + 1) + good[footer_at + 17:],
        "a record's length": good[:start + 1] + struct.pack("<Q", 1 << 40) + good[start + 9:],
        "an unknown record": good[:start] + b"\x55" + good[start + 1:],
        "cut": good[: len(good) - 3],
    }
    for _what, data in damaged.items():
        bad = tmp_path / "bad.mcap"
        bad.write_bytes(data)
        with bad.open("rb") as fh, pytest.raises(NotPlainSummary):
            read_mcap_summary(fh)


def test_summary_read_with_struct_reads_no_data_section(tmp_path, monkeypatch):
    """A footer whose summary start points into the data section (a flipped bit), or at a record
    longer than what is left before the footer, is refused after the first record's head, not
    after reading everything up to the footer; an empty summary section is read as one; a summary
    larger than `SUMMARY_MAX_BYTES` is left to the library too."""
    import io
    import struct

    from evproc.io import backends
    from evproc.io.backends import NotPlainSummary, read_mcap_summary

    good = _write(tmp_path / "s.mcap", _monotonic(2000, 6)).read_bytes()
    footer_at = len(good) - 8 - 29
    start = struct.unpack_from("<Q", good, footer_at + 9)[0]
    into_data = good[:footer_at + 9] + struct.pack("<Q", 8) + good[footer_at + 17:]  # the header record
    reads: list[int] = []

    class Counting(io.BytesIO):
        def read(self, n=-1):
            out = super().read(n)
            reads.append(len(out))
            return out

    with pytest.raises(NotPlainSummary):
        read_mcap_summary(Counting(into_data))
    assert start > 10_000 and max(reads) <= 37 and sum(reads) < 100
    reads.clear()  # a first record longer than what is left before the footer: refused at its head
    too_long = good[:start + 1] + struct.pack("<Q", footer_at - start - 8) + good[start + 9:]
    with pytest.raises(NotPlainSummary):
        read_mcap_summary(Counting(too_long))
    assert sum(reads) < 100
    reads.clear()  # an empty summary section (its start is the footer): read as one, not as damage
    empty = good[:footer_at + 9] + struct.pack("<Q", footer_at) + good[footer_at + 17:]
    got = read_mcap_summary(Counting(empty))
    assert got is not None and (got.schemas, got.channels, got.chunk_indexes, got.statistics) == ({}, {}, [], None)
    assert sum(reads) < 100
    monkeypatch.setattr(backends, "SUMMARY_MAX_BYTES", footer_at - start - 1)
    with pytest.raises(NotPlainSummary):
        read_mcap_summary(Counting(good))
    monkeypatch.setattr(backends, "SUMMARY_MAX_BYTES", footer_at - start)
    assert read_mcap_summary(Counting(good)) is not None


def test_the_chunk_crc_is_the_ieee_crc32():
    """The CRC the chunks are checked with (zlib-ng's where installed) is zlib's CRC-32."""
    import zlib

    from evproc.io.backends import _crc32

    data = np.random.default_rng(0).integers(0, 256, 100_003, dtype=np.uint8).tobytes()
    assert _crc32(data) == zlib.crc32(data) and _crc32(b"") == 0


def _zero_chunk(path: Path, k: int) -> None:
    """Zero 8 bytes in the middle of chunk `k`'s data (its CRC then fails)."""
    with path.open("rb") as fh:
        ci = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[k]  # type: ignore[union-attr]
    data = bytearray(path.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid: mid + 8] = bytes(8)
    path.write_bytes(bytes(data))


def test_a_damaged_last_chunk_loses_only_its_own_messages(tmp_path: Path) -> None:
    """The messages of good chunks that wait for a later chunk's log times (chunks overlapping in
    time) are given even when that later chunk is damaged (they were dropped, unsaid: review)."""
    times = _monotonic(300, 12) + [("/a", 1_500)]  # a late-written early message overlaps the chunks
    path = _write(tmp_path / "l.mcap", times, CompressionType.NONE)
    with path.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes  # type: ignore[union-attr]
    _zero_chunk(path, len(chunks) - 1)
    with path.open("rb") as fh:
        last = max(chunks, key=lambda c: c.chunk_start_offset)
        fh.seek(0)
        got: list[tuple[str, int, bytes]] = []
        with pytest.raises(DamageAtEnd, match="skipped 1 damaged chunk"):
            for m in _IndexedMcap(path, fh).messages(TOPICS):
                got.append(m)
    in_last = sum(1 for _t, t in times if last.message_start_time <= t <= last.message_end_time)
    assert len(got) >= len(times) - in_last and [t for _x, t, _d in got] == sorted(t for _x, t, _d in got)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_a_damaged_chunk_in_one_file_of_a_split_log_leaves_the_others(tmp_path: Path, compression) -> None:
    """A split log (two MCAP files): a damaged chunk in the first ended the merged stream, the
    second file unread; an lz4 chunk's damage (RuntimeError) ended it too (review)."""
    from evproc.io.backends import McapBackend

    a = _write(tmp_path / "a.mcap", [("/a", 1_000 + k) for k in range(200)], compression)
    b = _write(tmp_path / "b.mcap", [("/b", 5_000 + k) for k in range(200)], compression)
    _zero_chunk(a, 3)
    backend = McapBackend([a, b], tmp_path)
    got: list[tuple[str, int, bytes]] = []
    try:
        with pytest.raises(DamageAtEnd, match="a.mcap: skipped 1 damaged chunk"):
            for m in backend.messages(["/a", "/b"]):
                got.append(m)
    finally:
        backend.close()
    assert sum(1 for t, _x, _d in got if t == "/b") == 200 and 150 < sum(1 for t, _x, _d in got if t == "/a") < 200
