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
    )
