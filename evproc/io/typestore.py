"""Type stores for decoding and encoding ROS messages: rosbags' stores plus evproc's bundled types.

The bundled definitions (`msgdefs/pkg__Type.msg`) cover the event and ground-truth messages that
rosbags does not ship (and `tf2_msgs/TFMessage`, missing from its ROS 1 store). Definitions
embedded in a log are used by the readers, alone when they define all of the log's types
(`typestore_for_log`). `msgdefs/reference/ros{1,2}/` holds copies of rosbags' Noetic and Humble
definitions of the types evproc's fast codecs assume (`reference_types`); `msgdefs/reference/
known.json` the parse of the bundled definitions and of those evproc's writers embed, so that
neither is parsed again in each process (`bundled_types`, `known_definition`).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import re
from collections.abc import Iterable, Mapping
from importlib import resources
from types import MappingProxyType
from typing import Any

from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

try:  # (internals: one parse per message of a definition, `_types_from_msg`)
    from rosbags.typesys.msg import MSGParser, make_typesdict
except ImportError:  # pragma: no cover - another rosbags
    MSGParser = make_typesdict = None

logger = logging.getLogger(__name__)

ROS2_STORE = Stores.ROS2_HUMBLE
ROS1_STORE = Stores.ROS1_NOETIC


def _parse_folder(folder: Any) -> dict[str, object]:
    """Field definitions of the `pkg__Type.msg` files of `folder`, keyed `pkg/msg/Type`."""
    types: dict[str, object] = {}
    for entry in sorted(folder.iterdir(), key=str):
        if not entry.name.endswith(".msg"):
            continue
        pkg, name = entry.name[:-4].split("__")
        types.update(get_types_from_msg(entry.read_text(), f"{pkg}/msg/{name}"))
    return types


def bundled_folder() -> Any:
    """`msgdefs/`: the bundled definitions (`pkg__Type.msg`)."""
    return resources.files("evproc.io").joinpath("msgdefs")


@functools.cache
def bundled_types() -> Mapping[str, object]:
    """Field definitions of the bundled `.msg` files, keyed `pkg/msg/Type` (read-only): their parse,
    as `tools/msgdefs_reference.py` wrote it into `msgdefs/reference/known.json` (tests check it
    equals the parse of the files; parsing them takes ~6 ms)."""
    return MappingProxyType(fielddefs_from_json(_known()["bundled"]))


def reference_folder(ros_version: int) -> Any:
    """`msgdefs/reference/ros{1,2}/`: the bundled copies of rosbags' definitions (`.msg`)."""
    return resources.files("evproc.io").joinpath("msgdefs", "reference", f"ros{ros_version}")


@functools.cache
def reference_types(ros_version: int) -> Mapping[str, object]:
    """Field definitions of rosbags' ROS 1 Noetic (1) or ROS 2 Humble (2) store for the types the
    fast codecs assume, with their dependencies (`std_codecs.REFERENCE_TYPES`), as parsed from the
    bundled copies of their definitions (`msgdefs/reference/`): read from `ros{1,2}.json`, their
    parse written beside them by `tools/msgdefs_reference.py` (tests check both equal the stores):
    importing a store takes 55–65 ms, parsing the `.msg` files ~10 ms, reading the JSON ~1 ms."""
    import json

    text = resources.files("evproc.io").joinpath("msgdefs", "reference", f"ros{ros_version}.json").read_text()
    return MappingProxyType(fielddefs_from_json(json.loads(text)))


def _node_from_json(node: list[Any]) -> tuple[Any, Any]:
    kind, detail = Nodetype(node[0]), node[1]
    if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        return kind, (_node_from_json(detail[0]), detail[1])
    return kind, tuple(detail) if kind == Nodetype.BASE else detail


def fielddefs_from_json(data: Mapping[str, Any]) -> dict[str, object]:
    """Field definitions as rosbags holds them (`Typestore.fielddefs`: constants and fields as
    lists of tuples, `Nodetype`s) from their JSON form (`fielddefs_to_json`)."""
    return {name: ([tuple(c) for c in consts], [(f[0], _node_from_json(f[1])) for f in fields])
            for name, (consts, fields) in data.items()}


def fielddefs_to_json(defs: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON form of field definitions (`fielddefs_from_json` undoes it)."""

    def node(n: tuple[Any, Any]) -> list[Any]:
        kind, detail = n
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            return [int(kind), [node(detail[0]), detail[1]]]
        return [int(kind), list(detail) if kind == Nodetype.BASE else detail]

    return {name: [[list(c) for c in consts], [[f[0], node(f[1])] for f in fields]]
            for name, (consts, fields) in sorted(defs.items())}


_BUILTIN_TYPES = frozenset({"builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration"})
"""Types every store has (`Stores.EMPTY`)."""


@functools.cache
def builtin_types() -> Mapping[str, object]:
    """Field definitions of the types every store has (`Stores.EMPTY`: Time and Duration)."""
    return MappingProxyType(dict(get_typestore(Stores.EMPTY).fielddefs))


def defines_all(types: Mapping[str, Any], names: Iterable[str]) -> bool:
    """Do the field definitions `types` hold each of `names` and every type their fields use?"""
    todo, seen = list(names), set(_BUILTIN_TYPES)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        if name not in types:
            return False
        seen.add(name)
        for _field, (kind, detail) in types[name][1]:
            while kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):  # (element type, size)
                (kind, detail), _size = detail
            if kind == Nodetype.NAME:
                todo.append(detail)
    return True


def _build(store: Stores) -> Typestore:
    typestore = get_typestore(store)
    add_missing(typestore, bundled_types())
    return typestore


def same_definitions(defs: Mapping[str, Any], reference: Mapping[str, Any], names: Iterable[str]) -> bool:
    """Do `defs` and `reference` (name → (constants, fields), as `Typestore.fielddefs`) both hold
    every type of `names` with the same fields? The check behind every fast decoder."""
    return all(
        n in defs and n in reference and [tuple(f) for f in defs[n][1]] == [tuple(f) for f in reference[n][1]]
        for n in names
    )


def add_missing(typestore: Typestore, types: Mapping[str, object]) -> None:
    """Register the `types` the store does not know yet (known ones keep the store's definition)."""
    typestore.register({k: v for k, v in types.items() if k not in typestore.fielddefs})  # type: ignore[arg-type]


def ros2_typestore() -> Typestore:
    """A fresh ROS 2 (Humble) type store with the bundled types (CDR serialisation)."""
    return _build(ROS2_STORE)


def ros1_typestore() -> Typestore:
    """A fresh ROS 1 (Noetic) type store with the bundled types (ROS 1 serialisation)."""
    return _build(ROS1_STORE)


@functools.cache
def shared_ros2_typestore() -> Typestore:
    """A process-wide ROS 2 store for writing (never given log-embedded types)."""
    return ros2_typestore()


@functools.cache
def shared_ros1_typestore() -> Typestore:
    """A process-wide ROS 1 store for writing (message definitions and md5 sums)."""
    return ros1_typestore()


_MSG_SEPARATOR = "\n" + getattr(MSGParser, "Separator", "") + "\n"
"""Between the messages of a `ros1msg`/`ros2msg` definition (rosbags' own `MSGParser.Separator`;
two newlines where it has none, and then the whole text is parsed at once)."""


@functools.lru_cache(maxsize=512)
def _messages_of_section(section: str) -> tuple[Any, ...]:
    """rosbags' parse of one message of a definition (`MSG: name` and its lines): the messages of
    a log's schemas repeat (a Header and a Time in most), each is parsed once."""
    return tuple(MSGParser(section).specification())


def _types_from_msg(text: str, msgtype: str) -> dict[str, object]:
    """`get_types_from_msg(text, msgtype)`, each of its messages parsed once per process
    (`_messages_of_section`; the whole text in one parse where rosbags' internals are not as
    expected)."""
    if MSGParser is None or _MSG_SEPARATOR == "\n\n":
        return dict(get_types_from_msg(text, msgtype))
    sections = f"MSG: {msgtype}\n{text}".split(_MSG_SEPARATOR)
    if any(not part.startswith("MSG: ") for part in sections[1:]):
        return dict(get_types_from_msg(text, msgtype))  # (its error, as the whole text's parse gives)
    # a section but the last ends at its separator's newline: the whole text's parse sees it so
    messages = [m for i, part in enumerate(sections)
                for m in _messages_of_section(part + "\n" if i + 1 < len(sections) else part)]
    return dict(make_typesdict(messages))


def definition_key(msgtype: str, text: str) -> str:
    """The key of an embedded definition in `known.json`: SHA-256 of the type's name and text."""
    return hashlib.sha256(f"{msgtype}\n{text}".encode()).hexdigest()


@functools.cache
def _known() -> Mapping[str, Any]:
    import json

    return json.loads(resources.files("evproc.io").joinpath("msgdefs", "reference", "known.json").read_text())


def generated_definitions(typestore: Typestore, ros_version: int) -> dict[str, str]:
    """The definition `typestore` generates (as evproc's writers embed it, `ros_version` 1 or 2)
    for each type evproc reads fast or bundles, by type name: the texts of `known.json`."""
    from evproc.io.std_codecs import REFERENCE_TYPES

    names = sorted({*REFERENCE_TYPES, *(n for n in _parse_folder(bundled_folder()) if "/msg/" in n)})
    return {n: typestore.generate_msgdef(n, ros_version=ros_version)[0] for n in names}


def known_definition(msgtype: str, text: str, encoding: str) -> dict[str, object] | None:
    """`parse_embedded`'s answer for a definition evproc's writers embed (`msgdefs/reference/
    known.json`, written by `tools/msgdefs_reference.py` from rosbags' parse of the texts its
    stores generate; tests check they are still those texts and that parse), else None."""
    known = _known().get(encoding)
    names = None if known is None else known["texts"].get(definition_key(msgtype, text))
    if names is None:
        return None
    return fielddefs_from_json({n: known["types"][n] for n in names})


def parse_embedded(msgtype: str, text: str, encoding: str) -> dict[str, object]:
    """Parse a log-embedded definition (`ros1msg`/`ros2msg` text with `MSG:` sections, or `ros2idl`).

    `ros2idl` schemas (as `ros2 bag record` writes them) hold one `IDL: pkg/msg/Type` section per
    type, separated by lines of `=`, with `#include` lines that name the other sections: each
    section is parsed on its own, without its includes. A definition evproc's writers embed is
    not parsed: its parse is read (`known_definition`; parsing a log's ~10 takes ~12 ms).
    """
    known = known_definition(msgtype, text, encoding)
    if known is not None:
        return known
    return parse_definition(msgtype, text, encoding)


def parse_definition(msgtype: str, text: str, encoding: str) -> dict[str, object]:
    """`parse_embedded` by rosbags' parsers."""
    if encoding != "ros2idl":
        return _types_from_msg(text, msgtype)
    types: dict[str, object] = {}
    for section in re.split(r"^=+\s*$", text, flags=re.MULTILINE):
        body = "\n".join(
            line for line in section.splitlines() if not line.startswith("IDL:") and not line.lstrip().startswith("#include")
        )
        if body.strip():
            types.update(get_types_from_idl(body))
    return types


def embedded_types(defs: dict[str, tuple[str, str]]) -> dict[str, object]:
    """Field definitions of every type in the embedded definitions `{msgtype: (text, encoding)}`
    (the first definition of a type wins). One that cannot be parsed is logged and left out: its
    type is then decoded with the store's definition, if any."""
    types: dict[str, object] = {}
    for msgtype, (text, encoding) in defs.items():
        if not text:
            continue
        try:
            parsed = parse_embedded(msgtype, text, encoding)
        except Exception as exc:  # rosbags raises several unrelated classes on bad definitions
            logger.warning("cannot parse the embedded definition of %s: %s", msgtype, str(exc).splitlines()[0][:200])
            continue
        for name, fields in parsed.items():
            types.setdefault(name, fields)
    return types


def log_typestore(base: Typestore, embedded: dict[str, object]) -> Typestore:
    """The store to decode a log with: `base` (rosbags' store of its ROS version) plus the log's
    own definitions, which describe its bytes and so take precedence where they differ (a ROS 2
    Foxy `Marker` has no texture fields); `base` itself when none differs (the usual case: no
    copy of its 150 types)."""
    differ = [n for n in embedded if n in base.fielddefs and not same_definitions(embedded, base.fielddefs, [n])]
    if not differ:
        add_missing(base, embedded)
        return base
    try:
        store = _own_store(embedded)
    except Exception as exc:  # noqa: BLE001 - rosbags' classes; the store's definitions then
        logger.warning("cannot use the log's own definitions of %s: %s", ", ".join(sorted(differ)), exc)
        add_missing(base, embedded)
        return base
    logger.debug("the log redefines %s: its own definitions are used", ", ".join(sorted(differ)))
    add_missing(store, dict(base.fielddefs))
    return store


def _own_store(types: dict[str, object]) -> Typestore:
    """An empty store (builtin Time and Duration) with `types`; rosbags' exceptions when it refuses them."""
    store = get_typestore(Stores.EMPTY)
    store.register(types)  # type: ignore[arg-type]
    return store


def typestore_for_log(embedded: dict[str, object], msgtypes: Iterable[str], ros_store: Stores) -> Typestore:
    """The store to decode a log with, from its own definitions `embedded` (`embedded_types`):
    those alone when they define every type of its topics (`msgtypes`) and what these use, else
    rosbags' `ros_store` with them on top (`log_typestore`; a ROS 2 bag before Iron records no
    definitions). Importing a rosbags store takes 55–65 ms."""
    if embedded and defines_all(embedded, msgtypes):
        try:
            return _own_store(embedded)
        except Exception:  # noqa: BLE001, S110 - rosbags' classes: then as a log that defines too little
            pass
    return log_typestore(get_typestore(ros_store), embedded)
