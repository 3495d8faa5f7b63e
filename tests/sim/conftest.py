"""A small simulated log shared by the simulator tests (64×48 camera, so it is fast)."""

from __future__ import annotations

import numpy as np
import pytest

from evproc.config import SimConfig
from evproc.sim.camera import PAPER_D
from evproc.types import CameraModel

SMALL_F = 199.37 * 64 / 240


def small_camera() -> CameraModel:
    """The paper's lens scaled to 64x48 (same field of view and distortion)."""
    K = np.array([[SMALL_F, 0, 133.75 * 64 / 240], [0, SMALL_F, 113.99 * 48 / 180], [0, 0, 1]])
    return CameraModel(64, 48, K, np.array(PAPER_D), "plumb_bob", "dvs_optical_frame")


@pytest.fixture(scope="session")
def small_log(tmp_path_factory: pytest.TempPathFactory):
    """`aggressive-ball`, 1.0 s, seed 3, small camera, written as MCAP; returns (path, summary)."""
    from evproc.io.writer import LogWriter
    from evproc.sim.run import simulate

    path = tmp_path_factory.mktemp("sim") / "small.mcap"
    with LogWriter(path, "mcap") as w:
        summary = simulate("aggressive-ball", w, duration_s=1.0, seed=3, cfg=SimConfig(), camera=small_camera(), workers=0)
    return path, summary
