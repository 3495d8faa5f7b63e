"""What `evproc info` reports about a log, as one plain dict (the `--json` object)."""

from __future__ import annotations

from typing import Any

from evproc.io.reader import Log


def log_summary(log: Log) -> dict[str, Any]:
    """Topics, the streams evproc found, the events' count/size/rate and the event camera's model."""
    duration_s = max(log.end_ns - log.start_ns, 0) / 1e9
    events = None
    if log.streams["events"] is not None:
        count, triggers = log.count_events_and_triggers()
        width, height = log.events_size or ((log.camera.width, log.camera.height) if log.camera else (None, None))
        events = {
            "count": count,
            "width": width,
            "height": height,
            "rate_ev_s": count / duration_s if duration_s > 0 else None,
            "triggers": triggers,
        }
    camera = None
    if log.camera is not None:
        c = log.camera
        camera = {
            "width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "distortion_model": c.distortion_model, "D": [float(v) for v in c.D],
        }  # fmt: skip
    return {
        "path": str(log.path),
        "format": log.format,
        "start_ns": log.start_ns,
        "end_ns": log.end_ns,
        "duration_s": duration_s,
        "topics": [{"name": t.name, "type": t.msgtype, "count": t.count} for t in log.topics.values()],
        "streams": dict(log.streams),
        "events": events,
        "camera": camera,
        "damage": log.damage,
    }
