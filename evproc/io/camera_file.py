"""Camera calibration files for logs without `CameraInfo` (`--camera FILE`) and for the simulator.

Two YAML layouts are read:
- evproc's: `width, height, K` (3×3 nested list or 9 numbers), `D` (plumb_bob k1 k2 p1 p2 [k3]),
  optional `frame_id`;
- ROS `camera_calibration`'s: `image_width, image_height, camera_matrix.data,
  distortion_coefficients.data, distortion_model`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from evproc.config import read_yaml
from evproc.errors import InputError
from evproc.types import CameraModel


def camera_from_dict(data: Any, frame_id: str = "") -> CameraModel:
    """A `CameraModel` from a parsed YAML mapping (either layout). Raises `InputError`."""
    if not isinstance(data, dict):
        raise InputError("camera file must be a YAML mapping")
    try:
        if "camera_matrix" in data:
            width, height = int(data["image_width"]), int(data["image_height"])
            K = np.asarray(data["camera_matrix"]["data"], dtype=np.float64)
            D = np.asarray(data.get("distortion_coefficients", {}).get("data", []), dtype=np.float64)
            model = data.get("distortion_model", "plumb_bob")
        else:
            width, height = int(data["width"]), int(data["height"])
            K = np.asarray(data["K"], dtype=np.float64)
            D = np.asarray(data.get("D", []), dtype=np.float64)
            model = data.get("distortion_model", "plumb_bob")
    except KeyError as exc:
        raise InputError(f"camera file lacks {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"camera file has a malformed value: {exc}") from None
    if K.size != 9 or not np.all(np.isfinite(K)):
        raise InputError(f"camera K must have 9 finite numbers, has {K.size} of which "
                         f"{int(np.count_nonzero(np.isfinite(K)))} finite")
    if D.ndim != 1 or D.size not in (0, 4, 5, 8) or not np.all(np.isfinite(D)):
        raise InputError(f"camera D must have 4, 5 or 8 finite numbers (plumb_bob / rational), has {D.size} of "
                         f"which {int(np.count_nonzero(np.isfinite(D)))} finite")
    K = K.reshape(3, 3)
    if not (8 <= width <= 4096 and 8 <= height <= 4096):
        raise InputError(f"camera size {width}x{height} is out of range 8..4096")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0 or K[1, 0] or K[2, 0] or K[2, 1]:
        raise InputError("camera K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    if D.size == 0:
        D = np.zeros(5)
    elif D.size == 4:
        D = np.append(D, 0.0)
    return CameraModel(width, height, K, D, str(model), str(data.get("frame_id", frame_id)))


def load_camera_yaml(path: str | Path, frame_id: str = "") -> CameraModel:
    """Read a camera file (either layout); errors name the file."""
    path = Path(path)
    data = read_yaml(path, "camera file")
    try:
        return camera_from_dict(data, frame_id)
    except InputError as exc:
        raise InputError(exc.message, path) from None


def camera_to_dict(camera: CameraModel) -> dict[str, Any]:
    """evproc's layout, for writing a camera file."""
    return {
        "width": camera.width,
        "height": camera.height,
        "K": np.asarray(camera.K, dtype=float).tolist(),
        "D": np.asarray(camera.D, dtype=float).tolist(),
        "distortion_model": camera.distortion_model,
        "frame_id": camera.frame_id,
    }
