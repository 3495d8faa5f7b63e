"""Write decoded events to `.npz` (arrays `t_ns` int64, `x`, `y` uint16, `p` int8) or `.txt`
(Event Camera Dataset layout: `t_seconds x y polarity01` per line), streaming: memory stays
bounded by one message whatever the log's length.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from evproc.io.errors import DecodeError
from evproc.types import EVENT_DTYPES, Events

NS = 1_000_000_000


def write_npz(path: Path, chunks: Iterable[Events], count: int) -> int:
    """Stream `count` events into an uncompressed `.npz`, one `.npy` member per array.

    The member headers need the final length, hence `count` (from `Log.count_events`); the data
    are spooled to one temporary file per array, then stored in the zip. Returns events written.
    """
    spool = {name: path.with_name(f"{path.name}.{name}.npy") for name in EVENT_DTYPES}
    handles: dict[str, BinaryIO] = {}
    written = 0
    try:
        for name, dtype in EVENT_DTYPES.items():
            handles[name] = spool[name].open("wb")
            np.lib.format.write_array_header_1_0(
                handles[name], {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": (count,)}
            )
        for ev in chunks:
            n = min(len(ev), count - written)
            for name in EVENT_DTYPES:
                handles[name].write(np.ascontiguousarray(getattr(ev, name)[:n], dtype=EVENT_DTYPES[name]).tobytes())
            written += n
        for handle in handles.values():
            handle.close()
        if written != count:
            raise DecodeError(f"the events stream changed while reading: expected {count} events, read {written}", path)
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name in EVENT_DTYPES:
                zf.write(spool[name], arcname=f"{name}.npy")
    finally:
        for handle in handles.values():
            handle.close()
        for file in spool.values():
            file.unlink(missing_ok=True)
    return written


def format_txt(ev: Events, offset_ns: int = 0) -> str:
    """Lines `t_seconds x y polarity01` with exact nanosecond digits (no float rounding)."""
    if len(ev) == 0:
        return ""
    sec, nsec = np.divmod(ev.t_ns - offset_ns, NS)
    table = np.column_stack([sec, nsec, ev.x.astype(np.int64), ev.y.astype(np.int64), (ev.p > 0).astype(np.int64)])
    return "".join("%d.%09d %d %d %d\n" % tuple(row) for row in table.tolist())


def write_txt(path: Path, chunks: Iterable[Events], relative: bool = False) -> int:
    """Stream events to a text file; `relative` subtracts the first event's time."""
    written = 0
    offset = None
    with path.open("w") as fh:
        for ev in chunks:
            if len(ev) == 0:
                continue
            if offset is None:
                offset = int(ev.t_ns[0]) if relative else 0
            fh.write(format_txt(ev, offset))
            written += len(ev)
    return written
