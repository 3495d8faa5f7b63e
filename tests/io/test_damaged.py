"""Damaged logs: truncated containers are read up to the damage with a warning saying how much was
lost; random corruption gives a result or an `EvprocError`, never another exception."""

from __future__ import annotations

import shutil
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from evproc.errors import EvprocError
from evproc.io.reader import open_log
from tests.synthetic_logs import make_content, write_with_evproc, write_with_rosbags

KINDS = ["mcap", "rosbag1", "rosbag1-rosbags", "rosbag2-mcap", "rosbag2-sqlite3"]


def _write(kind: str, base, content):
    if kind == "mcap":
        return write_with_evproc(base / "l.mcap", "mcap", content), None
    if kind == "rosbag1":
        return write_with_evproc(base / "l.bag", "rosbag1", content), None
    if kind == "rosbag1-rosbags":
        return write_with_rosbags(base / "l.bag", "rosbag1", content), None
    bag = (write_with_evproc(base / "l_bag", "rosbag2", content) if kind == "rosbag2-mcap"
           else write_with_rosbags(base / "l_bag", "rosbag2-sqlite3", content))  # fmt: skip
    return bag, next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))


def _events(log):
    return np.concatenate([c.events.t_ns for _k, c in log.iter_streams(["events"])] or [np.empty(0, np.int64)])


@pytest.fixture(scope="module")
def content():
    return make_content(seed=2, messages_n=60, per_message=3000)


@pytest.mark.parametrize("kind", KINDS)
def test_truncated_reads_the_intact_part(tmp_path, content, kind, caplog, monkeypatch):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))  # where a truncated .db3's copy is made
    path, storage = _write(kind, tmp_path, content)
    with open_log(path) as log:
        full = _events(log)
        assert log.damage is None
    target = storage or path
    data = target.read_bytes()
    target.write_bytes(data[: int(len(data) * 0.7)])
    with caplog.at_level("WARNING"), open_log(path) as log:
        # the copy is already off the disk while it is read: a reader process killed now leaks nothing
        assert not list(scratch.iterdir())
        part = _events(log)
        assert log.damage and "could not be read" in log.damage or "lost" in log.damage
    assert any("damaged" in r.message for r in caplog.records)
    assert 0 < len(part) < len(full)
    np.testing.assert_array_equal(part, full[: len(part)])  # a prefix, nothing invented


@st.composite
def corruption(draw):
    cut = draw(st.floats(0.0, 1.0))
    flips = draw(st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=6))
    return cut, flips


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=25, deadline=None, derandomize=True,  # the same examples on every run (CI)
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damage=corruption())
@example(damage=(0.75, [(0.185824851842066, 12)]))  # an MCAP whose embedded Event definition lost `polarity`
def test_random_corruption_never_escapes(tmp_path_factory, kind, damage):
    small = make_content(seed=4, messages_n=5, per_message=50)
    base = tmp_path_factory.mktemp("c")
    scratch, saved = base / "tmp", tempfile.tempdir
    scratch.mkdir()
    tempfile.tempdir = str(scratch)  # where the reader's temporary copies (a truncated .db3) go
    try:
        path, storage = _write(kind, base, small)
        target = storage or path
        data = bytearray(target.read_bytes())
        cut, flips = damage
        for where, value in flips:
            data[int(where * (len(data) - 1))] = value
        target.write_bytes(bytes(data[: max(1, int(len(data) * cut))]) if cut < 1.0 else bytes(data))
        try:
            with open_log(path) as log:
                for _ in log.iter_streams(["events", "imu", "depth", "odometry", "obstacles", "event_labels", "segments"]):
                    pass
                log.count_events()
        except EvprocError:
            pass
        assert not list(scratch.iterdir())  # nothing left behind, whether the open failed or not
    finally:
        tempfile.tempdir = saved
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.parametrize("kind", ["rosbag1", "rosbag1-rosbags"])
def test_zeroed_runs_in_a_ros1_index_are_damage_not_a_crash(tmp_path, content, kind):
    """Zeros over each index record in turn (rosbags asserts on their sizes): an `EvprocError`
    or a read of what is intact, with the damage said, never another exception."""
    path, _ = _write(kind, tmp_path, content)
    data = path.read_bytes()
    starts = [i for i in range(len(data)) if data.startswith(b"op=\x04", i)][:4]  # index data records
    assert starts
    for i in starts:
        bad = bytearray(data)
        bad[max(0, i - 40): i + 80] = bytes(len(bad[max(0, i - 40): i + 80]))
        path.write_bytes(bytes(bad))
        try:
            with open_log(path) as log:
                _events(log)
        except EvprocError:
            pass


def test_a_damaged_chunk_is_skipped_and_placed_by_log_time_whatever_the_topics_read(tmp_path, content):
    """Zeros inside a chunk in the middle: that chunk is skipped and the later ones read (the rest
    was lost before), and the damage is placed by the chunk's log time, the same whatever the
    topics read."""
    path = write_with_evproc(tmp_path / "l.mcap", "mcap", content)
    data = bytearray(path.read_bytes())
    half = len(data) // 2
    data[half: half + 2000] = bytes(2000)
    path.write_bytes(bytes(data))
    texts = []
    duration_s = (int(content.all_events.t_ns[-1]) - int(content.all_events.t_ns[0])) * 1e-9
    for kinds in (["events"], ["events", "imu", "odometry", "depth"]):
        with open_log(path) as log:
            part = np.concatenate([c.events.t_ns for k, c in log.iter_streams(kinds) if k == "events"])
            texts.append(log.damage)
        assert log.damage and "skipped 1 damaged chunk(s), the others read" in log.damage
        assert 0 < part.size < content.all_events.t_ns.size
        assert (int(part[-1]) - int(content.all_events.t_ns[0])) * 1e-9 > 0.9 * duration_s  # read to the end
    spans = [t.split("the others read: ")[1].split(" s into the log")[0] for t in texts]
    assert spans[0] == spans[1]
    start_s = float(spans[0].split("–")[0])
    assert 0.1 * duration_s < start_s < 0.9 * duration_s


def test_damage_found_again_is_said_once(tmp_path, content):
    """A damaged log read twice (two passes, or other topics) kept the same damage twice."""
    path = write_with_evproc(tmp_path / "l.mcap", "mcap", content)
    data = bytearray(path.read_bytes())
    half = len(data) // 2
    data[half: half + 2000] = bytes(2000)
    path.write_bytes(bytes(data))
    with open_log(path) as log:
        for _ in range(2):
            for _item in log.iter_streams(["events"]):
                pass
        assert log.damage and log.damage.count("skipped 1 damaged chunk") == 1


@pytest.mark.parametrize("kind", ["rosbag1", "rosbag1-rosbags"])
def test_a_ros1_bag_with_nothing_readable_is_one_error_no_warning(tmp_path, content, kind, caplog):
    """A ROS 1 bag cut to 100 bytes: a warning ("read 0 messages from the intact first 0.00 MiB,
    0.00 MiB (87.0 %) ...") came before the error that refuses it (black-box test). Now the error
    alone; sizes under a MiB are said in bytes or KiB."""
    from evproc.io.backends import _size_text
    from evproc.io.errors import LogFormatError

    path, _ = _write(kind, tmp_path, content)
    path.write_bytes(path.read_bytes()[:100])
    with caplog.at_level("WARNING"), pytest.raises(LogFormatError, match="not a readable ROS 1 bag"):
        open_log(path)
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
    assert (_size_text(87), _size_text(5000), _size_text(3 * 2**20)) == ("87 bytes", "4.9 KiB", "3.00 MiB")


def test_a_ros2_bags_data_file_of_zeros_is_said_to_lack_the_magic(tmp_path, content):
    """A ROS 2 bag whose MCAP data file is zeros was "no readable record after the magic bytes"
    (it has none: black-box test); now it says so."""
    from evproc.io.errors import LogFormatError

    bag, storage = _write("rosbag2-mcap", tmp_path, content)
    storage.write_bytes(bytes(1000))
    with pytest.raises(LogFormatError, match="does not start with the MCAP magic bytes"):
        open_log(bag)
