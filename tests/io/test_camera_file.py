"""Camera calibration files: evproc's layout and ROS camera_calibration's, with validation."""

from __future__ import annotations

import numpy as np
import pytest

from evproc.errors import InputError
from evproc.io.camera_file import camera_from_dict, camera_to_dict, load_camera_yaml


def test_evproc_layout_round_trip(tmp_path):
    cam = camera_from_dict({"width": 64, "height": 48, "K": [50, 0, 32, 0, 50, 24, 0, 0, 1], "D": [0.1, 0, 0, 0]})
    assert cam.D.shape == (5,) and cam.fx == 50 and cam.cy == 24
    import yaml

    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(camera_to_dict(cam)))
    again = load_camera_yaml(path)
    np.testing.assert_array_equal(again.K, cam.K)
    np.testing.assert_array_equal(again.D, cam.D)


def test_ros_camera_calibration_layout():
    cam = camera_from_dict({
        "image_width": 346, "image_height": 260, "distortion_model": "plumb_bob",
        "camera_matrix": {"rows": 3, "cols": 3, "data": [255.5, 0, 171.2, 0, 256.1, 129.7, 0, 0, 1]},
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [-0.31, 0.12, 0.001, -0.002, 0]},
    })  # fmt: skip
    assert (cam.width, cam.height, cam.fx, cam.cx) == (346, 260, 255.5, 171.2)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"width": 64, "height": 48, "K": [1, 2, 3], "D": [0, 0, 0, 0]}, "9 finite numbers"),
        ({"width": 64}, "lacks"),
        ({"width": 64, "height": 48, "K": [50, 0, 32, 0, 50, 24, 0, 0, 1], "D": [0]}, "4, 5 or 8"),
        ({"width": 2, "height": 48, "K": [50, 0, 32, 0, 50, 24, 0, 0, 1], "D": []}, "out of range"),
        ({"width": 64, "height": 48, "K": [-5, 0, 32, 0, 50, 24, 0, 0, 1], "D": []}, "fx, fy > 0"),
        ([1, 2], "mapping"),
    ],
)
def test_invalid_files_are_input_errors(data, message):
    with pytest.raises(InputError, match=message):
        camera_from_dict(data)


def test_a_folder_or_binary_file_is_an_input_error(tmp_path):
    from evproc.errors import InputError
    from evproc.io.camera_file import load_camera_yaml

    with pytest.raises(InputError, match="cannot read camera file"):
        load_camera_yaml(tmp_path)
    binary = tmp_path / "c.yaml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="not a text file"):
        load_camera_yaml(binary)
