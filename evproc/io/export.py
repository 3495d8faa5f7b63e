"""Write decoded events to `.npz` (arrays `t_ns` int64, `x`, `y` uint16, `p` int8, and `trigger_*`
arrays where the log has external triggers) or `.txt`
(Event Camera Dataset layout: `t_seconds x y polarity01` per line), streaming: memory stays
bounded by one message whatever the log's length.
"""

from __future__ import annotations

import shutil
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from evproc.types import EVENT_DTYPES, EventChunk, Events

NS = 1_000_000_000


TRIGGER_DTYPES = {"trigger_t_ns": np.int64, "trigger_id": np.uint16, "trigger_polarity": np.int8}


def write_npz(path: Path, chunks: Iterable[EventChunk]) -> tuple[int, int]:
    """Stream events into an uncompressed `.npz`, one `.npy` member per array.

    Arrays `t_ns, x, y, p`; plus `trigger_t_ns, trigger_id, trigger_polarity` when the log has
    external-trigger events. The arrays are spooled to one temporary file each (the `.npy` headers
    need the final length), then copied into the zip in blocks. Returns (events, triggers).
    """
    columns = {**EVENT_DTYPES, **TRIGGER_DTYPES}
    spool = {name: path.with_name(f"{path.name}.{name}.raw") for name in columns}
    handles: dict[str, BinaryIO] = {}
    counts = {"events": 0, "triggers": 0}
    try:
        for name in columns:
            handles[name] = spool[name].open("wb")
        for chunk in chunks:
            parts = [(chunk.events, EVENT_DTYPES, "events", "")]
            if chunk.triggers is not None and len(chunk.triggers):
                parts.append((chunk.triggers, TRIGGER_DTYPES, "triggers", "trigger_"))
            for source, dtypes, key, prefix in parts:
                for name, dtype in dtypes.items():
                    column = getattr(source, name[len(prefix) :])
                    handles[name].write(np.ascontiguousarray(column, dtype=dtype).tobytes())
                counts[key] += len(source)
        for handle in handles.values():
            handle.close()
        members = dict(EVENT_DTYPES) | (TRIGGER_DTYPES if counts["triggers"] else {})
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, dtype in members.items():
                n = counts["triggers" if name.startswith("trigger_") else "events"]
                with zf.open(f"{name}.npy", "w", force_zip64=True) as member, spool[name].open("rb") as raw:
                    header = {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": (n,)}
                    np.lib.format.write_array_header_1_0(member, header)
                    shutil.copyfileobj(raw, member, 1 << 20)
    finally:
        for handle in handles.values():
            handle.close()
        for file in spool.values():
            file.unlink(missing_ok=True)
    return counts["events"], counts["triggers"]


def format_txt(ev: Events, offset_ns: int = 0) -> str:
    """Lines `t_seconds x y polarity01` with exact nanosecond digits (no float rounding)."""
    if len(ev) == 0:
        return ""
    sec, nsec = np.divmod(ev.t_ns - offset_ns, NS)
    table = np.column_stack([sec, nsec, ev.x.astype(np.int64), ev.y.astype(np.int64), (ev.p > 0).astype(np.int64)])
    return "".join("%d.%09d %d %d %d\n" % tuple(row) for row in table.tolist())


def write_txt(path: Path, chunks: Iterable[EventChunk], relative: bool = False) -> int:
    """Stream change events to a text file (triggers are not written); `relative` subtracts the
    first event's time."""
    written = 0
    offset = None
    with path.open("w") as fh:
        for chunk in chunks:
            ev = chunk.events
            if len(ev) == 0:
                continue
            if offset is None:
                offset = int(ev.t_ns[0]) if relative else 0
            fh.write(format_txt(ev, offset))
            written += len(ev)
    return written
