"""Type stores: the bundled reference definitions equal rosbags' stores, and a log that defines
all its types is decoded without rosbags' store of its ROS version."""

from __future__ import annotations

import sys

import pytest
from rosbags.typesys import get_typestore

from evproc.io.reader import open_log
from evproc.io.std_codecs import LAYOUT_TYPES, REFERENCE_TYPES
from evproc.io.typestore import ROS1_STORE, ROS2_STORE, defines_all, reference_types
from tests.synthetic_logs import make_content, write_with_evproc, write_with_rosbags


@pytest.mark.parametrize(("version", "store"), [(1, ROS1_STORE), (2, ROS2_STORE)])
def test_reference_definitions_equal_rosbags_stores(version, store):
    """If this fails after a rosbags update, run `python tools/msgdefs_reference.py`."""
    ref, full = reference_types(version), get_typestore(store).fielddefs
    assert defines_all(ref, REFERENCE_TYPES)
    for name, defs in ref.items():
        assert [tuple(f) for f in defs[1]] == [tuple(f) for f in full[name][1]], name
    # every type a fast codec assumes that the store has is in the reference when a fast type uses it
    for names in LAYOUT_TYPES.values():
        assert defines_all(full, [names[0]]) and names[0] in ref


def test_defines_all_follows_fields_arrays_and_sequences():
    ref = reference_types(2)
    assert defines_all(ref, ["visualization_msgs/msg/MarkerArray"])  # a sequence of Marker, and so on
    partial = {k: v for k, v in ref.items() if k != "geometry_msgs/msg/Point"}  # used inside Marker
    assert not defines_all(partial, ["visualization_msgs/msg/MarkerArray"])
    assert not defines_all(ref, ["nav_msgs/msg/Path"])


@pytest.mark.parametrize("kind", ["mcap", "rosbag1", "rosbag2-sqlite3"])
def test_a_log_defining_its_types_needs_no_rosbags_store(tmp_path, kind, monkeypatch):
    """MCAP and ROS 1 logs carry their definitions: the reader uses them alone (and the fast
    codecs); a ROS 2 sqlite3 bag written without definitions takes rosbags' store."""
    content = make_content(seed=3, messages_n=4, per_message=20)
    if kind == "rosbag2-sqlite3":
        path = write_with_rosbags(tmp_path / "b", "rosbag2-sqlite3", content)
    else:
        path = write_with_evproc(tmp_path / ("l.mcap" if kind == "mcap" else "l.bag"), kind, content)
    for mod in [m for m in sys.modules if m.startswith("rosbags.typesys.stores.") and not m.endswith(".empty")]:
        monkeypatch.delitem(sys.modules, mod)
    with open_log(path) as log:
        imported = {m for m in sys.modules if m.startswith("rosbags.typesys.stores.") and not m.endswith(".empty")}
        streams = {k: v for k, v in log.streams.items() if v}
        assert {"events", "imu", "depth"} <= set(streams)
        items = list(log.iter_streams(["imu", "odometry", "depth"]))
        assert len(items) > 0 and not log.stats.undecodable_messages
        carried = {t.msgtype for t in log.topics.values()} & set(LAYOUT_TYPES)
        assert carried and all(log._std_fast[t] for t in carried)  # the fast codecs for all of them
    if kind == "rosbag2-sqlite3" and not any(t.definition for t in log.topics.values()):
        assert imported
    else:
        assert not imported
