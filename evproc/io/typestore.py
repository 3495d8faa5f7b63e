"""Type stores for decoding and encoding ROS messages: rosbags' stores plus evproc's bundled types.

The bundled definitions (`msgdefs/pkg__Type.msg`) cover the event and ground-truth messages that
rosbags does not ship (and `tf2_msgs/TFMessage`, missing from its ROS 1 store). Definitions embedded in a log are registered on top by the readers.
"""

from __future__ import annotations

import functools
import logging
import re
from collections.abc import Iterable, Mapping
from importlib import resources
from typing import Any

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

logger = logging.getLogger(__name__)

ROS2_STORE = Stores.ROS2_HUMBLE
ROS1_STORE = Stores.ROS1_NOETIC


def bundled_types() -> dict[str, object]:
    """Field definitions of the bundled `.msg` files, keyed `pkg/msg/Type`."""
    types: dict[str, object] = {}
    for entry in sorted(resources.files("evproc.io").joinpath("msgdefs").iterdir(), key=str):
        if not entry.name.endswith(".msg"):
            continue
        pkg, name = entry.name[:-4].split("__")
        types.update(get_types_from_msg(entry.read_text(), f"{pkg}/msg/{name}"))
    return types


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


def add_missing(typestore: Typestore, types: dict[str, object]) -> None:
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


def parse_embedded(msgtype: str, text: str, encoding: str) -> dict[str, object]:
    """Parse a log-embedded definition (`ros1msg`/`ros2msg` text with `MSG:` sections, or `ros2idl`).

    `ros2idl` schemas (as `ros2 bag record` writes them) hold one `IDL: pkg/msg/Type` section per
    type, separated by lines of `=`, with `#include` lines that name the other sections: each
    section is parsed on its own, without its includes.
    """
    if encoding != "ros2idl":
        return dict(get_types_from_msg(text, msgtype))
    types: dict[str, object] = {}
    for section in re.split(r"^=+\s*$", text, flags=re.MULTILINE):
        body = "\n".join(
            line for line in section.splitlines() if not line.startswith("IDL:") and not line.lstrip().startswith("#include")
        )
        if body.strip():
            types.update(get_types_from_idl(body))
    return types


def register_embedded(typestore: Typestore, defs: dict[str, tuple[str, str]]) -> list[str]:
    """Register embedded definitions `{msgtype: (text, encoding)}` for types the store lacks.

    Returns the types that could not be parsed (they stay undecodable; logged, not fatal).
    """
    failed: list[str] = []
    for msgtype, (text, encoding) in defs.items():
        if msgtype in typestore.fielddefs or not text:
            continue
        try:
            types = parse_embedded(msgtype, text, encoding)
            add_missing(typestore, types)
        except Exception as exc:  # rosbags raises several unrelated classes on bad definitions
            logger.warning("cannot parse the embedded definition of %s: %s", msgtype, str(exc).splitlines()[0][:200])
            failed.append(msgtype)
    return failed
