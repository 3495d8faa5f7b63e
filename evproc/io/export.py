"""Write decoded events to `.npz` (arrays `t_ns` int64, `x`, `y` uint16, `p` int8) or `.txt`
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

from evproc.types import EVENT_DTYPES, Events

NS = 1_000_000_000


def write_npz(path: Path, chunks: Iterable[Events]) -> int:
    """Stream events into an uncompressed `.npz`, one `.npy` member per array; returns the count.

    The arrays are spooled to one temporary file each (the `.npy` headers need the final length),
    then copied into the zip in blocks.
    """
    spool = {name: path.with_name(f"{path.name}.{name}.raw") for name in EVENT_DTYPES}
    handles: dict[str, BinaryIO] = {}
    written = 0
    try:
        for name in EVENT_DTYPES:
            handles[name] = spool[name].open("wb")
        for ev in chunks:
            for name, dtype in EVENT_DTYPES.items():
                handles[name].write(np.ascontiguousarray(getattr(ev, name), dtype=dtype).tobytes())
            written += len(ev)
        for handle in handles.values():
            handle.close()
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, dtype in EVENT_DTYPES.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as member, spool[name].open("rb") as raw:
                    header = {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": (written,)}
                    np.lib.format.write_array_header_1_0(member, header)
                    shutil.copyfileobj(raw, member, 1 << 20)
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
