"""Options and helpers shared by the commands (no heavy imports here)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from evproc.config import IoConfig


def io_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Topic overrides and polarity fix; the command receives them as `io_config: IoConfig`."""
    options = [
        click.option("--events-topic", default=None, help="Events topic (default: found by message type)."),
        click.option("--imu-topic", default=None, help="IMU topic."),
        click.option("--depth-topic", default=None, help="Depth image topic."),
        click.option("--camera-info-topic", default=None, help="CameraInfo topic of the event camera."),
        click.option("--odometry-topic", default=None, help="Odometry or PoseStamped topic."),
        click.option("--polarity-inverted", is_flag=True, help="Invert polarity (Gazebo DVS plugin logs)."),
        click.option(
            "--camera", "camera_file", default=None, type=click.Path(dir_okay=False),
            help="Event camera calibration YAML (width, height, K, D) for logs without CameraInfo.",
        ),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def io_config_from(kwargs: dict[str, Any]) -> IoConfig:
    """Pop the `io_options` values from a command's kwargs into an `IoConfig`."""
    return IoConfig(
        events_topic=kwargs.pop("events_topic"),
        imu_topic=kwargs.pop("imu_topic"),
        depth_topic=kwargs.pop("depth_topic"),
        camera_info_topic=kwargs.pop("camera_info_topic"),
        odometry_topic=kwargs.pop("odometry_topic"),
        polarity_inverted=kwargs.pop("polarity_inverted"),
        camera_file=kwargs.pop("camera_file"),
    )


def read_report(log: Any) -> list[str]:
    """Lines saying what the reader dropped, repaired or could not read (empty when nothing)."""
    st = log.stats
    lines = []
    if st.events_outside_sensor:
        w, h = log.sensor_size()
        lines.append(f"dropped {st.events_outside_sensor} events outside the {w}x{h} sensor")
    if st.events_unsorted_messages:
        lines.append(f"sorted {st.events_unsorted_messages} event messages whose events were out of time order")
    if st.empty_event_messages:
        lines.append(f"{st.empty_event_messages} event messages were empty")
    for topic, n in st.undecodable_messages.items():
        lines.append(f"skipped {n} undecodable messages on {topic}")
    if log.damage:
        lines.append(f"damaged log: {log.damage}")
    return lines
