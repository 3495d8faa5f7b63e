"""Every parameter of evproc as typed dataclasses with documented defaults; YAML in and out.

Each stage has one section; `Config` holds them all. Every output folder gets the resolved
configuration as `config.yaml` (`dump_yaml`), which `load_yaml` reads back unchanged.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from evproc.errors import InputError


@dataclass
class IoConfig:
    """Reading logs. Topics left `None` are found by message type (SPEC §2)."""

    events_topic: str | None = None
    imu_topic: str | None = None
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    odometry_topic: str | None = None
    polarity_inverted: bool = False
    """The Gazebo DVS plugin inverts polarity; set to undo it."""


# --- section: sim (owned by the simulator) ---
# --- end section: sim ---

# --- section: compensation ---
# --- end section: compensation ---

# --- section: detection ---
# --- end section: detection ---

# --- section: planning ---
# --- end section: planning ---


@dataclass
class Config:
    """The whole configuration; sections are added as the stages land."""

    io: IoConfig = field(default_factory=IoConfig)


def to_dict(obj: Any) -> Any:
    """Dataclass tree → plain dict/list/scalars (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where)
            except (TypeError, ValueError, InputError):
                continue
        raise InputError(f"{where}: {value!r} is not a {tp}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        seq = [_coerce(inner, v, where) for v in value]
        return tuple(seq) if origin is tuple else seq
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls: type, data: Any, where: str = "config") -> Any:
    """Plain dict → dataclass `cls`, checking names and types; missing keys keep their defaults."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {', '.join(unknown)}")
    kwargs = {k: _coerce(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def dump_yaml(config: Any) -> str:
    """The configuration as YAML text."""
    return yaml.safe_dump(to_dict(config), sort_keys=False)


def load_yaml(path: str | Path, cls: type = Config) -> Any:
    """Read a YAML configuration file into `cls` (default `Config`)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise InputError(f"cannot read configuration: {exc.strerror}", path) from None
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML: {str(exc).splitlines()[0]}", path) from None
    try:
        return from_dict(cls, data)
    except InputError as exc:
        raise InputError(exc.message, path) from None
