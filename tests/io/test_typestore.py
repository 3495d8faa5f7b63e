"""Type stores: the bundled reference definitions equal rosbags' stores, and a log that defines
all its types is decoded without rosbags' store of its ROS version."""

from __future__ import annotations

import sqlite3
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
    from evproc.io.typestore import add_missing, bundled_types

    typestore = get_typestore(store)
    add_missing(typestore, bundled_types())  # tf2_msgs/TFMessage, missing from the ROS 1 store
    ref, full = reference_types(version), typestore.fielddefs
    assert defines_all(ref, REFERENCE_TYPES)
    for name, defs in ref.items():
        assert [tuple(f) for f in defs[1]] == [tuple(f) for f in full[name][1]], name
    assert set(LAYOUT_TYPES) <= set(ref)  # every fast type, with what it uses


@pytest.mark.parametrize("version", [1, 2])
def test_the_bundled_parse_is_the_parse_of_the_bundled_definitions(version):
    """`ros{1,2}.json` (what the reader loads) is the parse of the `.msg` copies beside it, with
    rosbags' types (lists, tuples, `Nodetype`); if this fails, run `python tools/msgdefs_reference.py`."""
    from evproc.io.typestore import _parse_folder, fielddefs_from_json, fielddefs_to_json, reference_folder

    parsed = _parse_folder(reference_folder(version))
    loaded = dict(reference_types(version))
    assert loaded == parsed
    assert repr(sorted(loaded.items())) == repr(sorted(parsed.items()))  # the same types inside, not only equal values
    assert fielddefs_from_json(fielddefs_to_json(parsed)) == parsed


def test_defines_all_follows_fields_arrays_and_sequences():
    ref = reference_types(2)
    assert defines_all(ref, ["visualization_msgs/msg/MarkerArray"])  # a sequence of Marker, and so on
    partial = {k: v for k, v in ref.items() if k != "geometry_msgs/msg/Point"}  # used inside Marker
    assert not defines_all(partial, ["visualization_msgs/msg/MarkerArray"])
    assert not defines_all(ref, ["nav_msgs/msg/Path"])


@pytest.mark.parametrize("kind", ["mcap", "rosbag1", "rosbag2-sqlite3", "rosbag2-sqlite3-humble"])
def test_a_log_defining_its_types_needs_no_rosbags_store(tmp_path, kind, monkeypatch):
    """MCAP, ROS 1 and ROS 2 Iron+ sqlite3 logs carry their definitions: the reader uses them
    alone (and the fast codecs); a sqlite3 bag of Humble or before records none and takes
    rosbags' store."""
    content = make_content(seed=3, messages_n=4, per_message=20)
    if kind.startswith("rosbag2-sqlite3"):
        path = write_with_rosbags(tmp_path / "b", "rosbag2-sqlite3", content)
        if kind.endswith("humble"):
            db = sqlite3.connect(next(path.glob("*.db3")))
            db.execute("DROP TABLE message_definitions")
            db.commit()
            db.close()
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
    assert bool(imported) == kind.endswith("humble"), imported
    assert any(t.definition for t in log.topics.values()) != kind.endswith("humble")


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1"])
def test_a_standard_log_is_opened_and_read_without_building_a_type_store(tmp_path, fmt):
    """Every message of evproc's streams has a struct codec where the log's definitions are the
    standard ones: no generic decoder, so no type store (~20 ms to register its types)."""
    from evproc.io.reader import STREAM_KINDS

    path = write_with_evproc(tmp_path / ("log.mcap" if fmt == "mcap" else "log.bag"), fmt, make_content(seed=5))
    with open_log(path) as log:
        assert log.camera is not None and log.depth_camera is not None and log.tf.frames
        items = list(log.iter_streams(STREAM_KINDS))
        assert {k for k, _ in items} >= {"events", "imu", "depth", "odometry", "obstacles", "segments", "event_labels"}
        assert log._store is None and not log.stats.undecodable_messages
        assert log.typestore.fielddefs  # built when asked for


def test_definitions_parsed_message_by_message_equal_rosbags_whole_parse():
    """`_types_from_msg` (each message of a definition parsed once per process) gives what
    `get_types_from_msg` gives on the whole text, for definitions with dependencies (ROS 2 and
    ROS 1 texts as writers embed them), and fails where it fails."""
    from rosbags.typesys import get_types_from_msg

    from evproc.io.typestore import _types_from_msg

    texts = {}
    for version, store in ((2, ROS2_STORE), (1, ROS1_STORE)):
        ts = get_typestore(store)
        for name in ("nav_msgs/msg/Odometry", "sensor_msgs/msg/Imu", "visualization_msgs/msg/MarkerArray",
                     "sensor_msgs/msg/CameraInfo", "geometry_msgs/msg/TransformStamped"):
            text, _md5 = ts.generate_msgdef(name, ros_version=version)
            texts[(name, version)] = text
    assert any("=" * 80 in t for t in texts.values())
    for (name, _v), text in texts.items():
        assert _types_from_msg(text, name) == dict(get_types_from_msg(text, name))
        assert _types_from_msg(text, name) == dict(get_types_from_msg(text, name))  # from the cache
    text = texts[("nav_msgs/msg/Odometry", 2)]
    raised = 0
    for broken in (text.replace("=" * 80, "=" * 79, 1), text + "\n" + "=" * 80 + "\n",
                   text.replace("\nMSG: ", "\n MSG: ", 1), text.replace("float64", "float65", 1),
                   text.replace("\nMSG: ", "\nMSG:", 1)):
        try:
            whole = dict(get_types_from_msg(broken, "nav_msgs/msg/Odometry"))
        except Exception as exc:  # noqa: BLE001 - rosbags' classes
            raised += 1
            with pytest.raises(type(exc)):
                _types_from_msg(broken, "nav_msgs/msg/Odometry")
        else:
            assert _types_from_msg(broken, "nav_msgs/msg/Odometry") == whole
    assert raised >= 3


def test_the_known_parse_of_the_bundled_definitions_is_their_parse():
    """`bundled_types` (read from `known.json`) is the parse of the bundled `.msg` files; if this
    fails, run `python tools/msgdefs_reference.py`."""
    from evproc.io.typestore import _parse_folder, bundled_folder, bundled_types

    parsed = _parse_folder(bundled_folder())
    assert dict(bundled_types()) == parsed and len(parsed) >= 8
    assert repr(sorted(bundled_types().items())) == repr(sorted(parsed.items()))


@pytest.mark.parametrize("version", [1, 2])
def test_the_definitions_evproc_writes_are_known_with_rosbags_parse(version):
    """Each definition the stores generate for the types evproc writes (`generated_definitions`)
    is in `known.json` with rosbags' parse of its text, and an unknown text is parsed; if this
    fails after a rosbags update, run `python tools/msgdefs_reference.py`."""
    from evproc.io.typestore import (
        generated_definitions,
        known_definition,
        parse_definition,
        parse_embedded,
        ros1_typestore,
        ros2_typestore,
    )

    texts = generated_definitions(ros1_typestore() if version == 1 else ros2_typestore(), version)
    assert {"dvs_msgs/msg/EventArray", "evproc_msgs/msg/EventLabels", "nav_msgs/msg/Odometry"} <= set(texts)
    encoding = f"ros{version}msg"
    for msgtype, text in texts.items():
        known = known_definition(msgtype, text, encoding)
        assert known is not None, msgtype
        parsed = parse_definition(msgtype, text, encoding)
        assert known == parsed and repr(sorted(known.items())) == repr(sorted(parsed.items())), msgtype
    text = texts["nav_msgs/msg/Odometry"]
    assert known_definition("nav_msgs/msg/Odometry", text + "\n", encoding) is None
    assert known_definition("nav_msgs/msg/Odometry", text, "ros2idl") is None
    changed = text.replace("float64 x", "float32 x", 1)
    assert known_definition("nav_msgs/msg/Odometry", changed, encoding) is None
    assert parse_embedded("nav_msgs/msg/Odometry", changed, encoding) == parse_definition("nav_msgs/msg/Odometry", changed, encoding)
    assert parse_embedded("nav_msgs/msg/Odometry", changed, encoding) != parse_embedded("nav_msgs/msg/Odometry", text, encoding)


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1", "rosbag2"])
def test_logs_evproc_writes_are_opened_without_parsing_a_definition(tmp_path, fmt, monkeypatch):
    """Every definition a `LogWriter` embeds is known (`known_definition`): opening such a log
    parses none."""
    from evproc.io import typestore

    content = make_content(seed=4, messages_n=3, per_message=10)
    path = write_with_evproc(tmp_path / ("log.mcap" if fmt == "mcap" else "log.bag" if fmt == "rosbag1" else "b"), fmt, content)
    parsed = []
    real = typestore.parse_definition
    monkeypatch.setattr(typestore, "parse_definition", lambda *a: parsed.append(a[0]) or real(*a))
    with open_log(path) as log:
        assert {t.definition_encoding for t in log.topics.values() if t.definition} == {"ros1msg" if fmt == "rosbag1" else "ros2msg"}
        assert len([t for t in log.topics.values() if t.definition]) >= 4
        log.typestore  # noqa: B018 - its store too
    assert parsed == []
