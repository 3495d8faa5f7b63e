"""`evproc info LOG [--json]`: topics like `ros2 bag info`, plus the streams evproc found."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import click

from evproc.cli.common import io_config_from, io_options


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def _when(t_ns: int) -> str:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    stamp = datetime.fromtimestamp(sec, tz=UTC).strftime("%Y-%m-%d %H:%M:%S")
    return f"{stamp}.{nsec:09d} UTC ({sec}.{nsec:09d} s)"


def format_summary(s: dict, size_bytes: int) -> str:
    """The human-readable form of `log_summary`'s dict."""
    lines = [
        f"Path:              {s['path']}",
        f"Format:            {s['format']}",
        f"Size:              {size_bytes / 2**20:.1f} MiB",
        f"Duration:          {s['duration_s']:.3f} s",
        f"Start:             {_when(s['start_ns'])}",
        f"End:               {_when(s['end_ns'])}",
        f"Messages:          {sum(t['count'] for t in s['topics'])}",
        "Topic information:",
    ]
    width = max((len(t["name"]) for t in s["topics"]), default=0)
    twidth = max((len(t["type"]) for t in s["topics"]), default=0)
    for t in s["topics"]:
        lines.append(f"  {t['name']:<{width}}  {t['type']:<{twidth}}  {t['count']:>9}")
    lines.append("Streams found:")
    for kind, topic in s["streams"].items():
        lines.append(f"  {kind:<18} {topic or '-'}")
    ev = s["events"]
    if ev is not None:
        rate = f"{ev['rate_ev_s'] / 1e6:.3f} Mev/s" if ev["rate_ev_s"] is not None else "n/a"
        lines.append(f"Events:            {ev['count']} ({ev['width']}x{ev['height']}, {rate}, {ev['triggers']} triggers)")
    else:
        lines.append("Events:            none")
    cam = s["camera"]
    if cam is not None:
        d = ", ".join(f"{v:.4g}" for v in cam["D"])
        lines.append(
            f"Camera:            {cam['width']}x{cam['height']} fx={cam['fx']:.2f} fy={cam['fy']:.2f} "
            f"cx={cam['cx']:.2f} cy={cam['cy']:.2f} {cam['distortion_model']} D=[{d}]"
        )
    else:
        lines.append("Camera:            none (no CameraInfo for the event camera)")
    if s.get("damage"):
        lines.append(f"Damaged:           {s['damage']}")
    return "\n".join(lines)


@click.command()
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@io_options
def info(log: Path, as_json: bool, **kwargs: object) -> None:
    """Show LOG's topics and the streams evproc found (ROS 1 bag, ROS 2 bag folder or MCAP file)."""
    from evproc.io.reader import open_log
    from evproc.io.summary import log_summary

    with open_log(log, io_config_from(kwargs)) as opened:
        summary = log_summary(opened)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(format_summary(summary, _size(log)))
