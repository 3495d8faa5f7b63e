"""Compensation benchmark: events/s and ms per 15,000-event batch for each method, on one core.

End to end from decoded `Events` to warped coordinates and the density metrics: undistortion
lookup, per-event rotations (`mean10`, and `integrate` for the costliest method), the warp,
rounding and the count image. The reference, run in the same process on the same events, is a
plain `np.bincount` accumulation of the raw pixel indices (the cheapest possible event image);
`ratio` = method rate / reference rate.
"""

from __future__ import annotations


import numpy as np

from evproc import compensation as comp
from evproc.bench import BenchRow, best_seconds
from evproc.geometry import so3_exp
from evproc.types import CameraModel, Events

BATCH = 15_000
TARGET = ">= 20 Mev/s (0.75 ms/batch)"
PAPER = "0.5-1 s per 15,000-event batch (0.015-0.03 Mev/s)"


def _camera() -> CameraModel:
    K = np.array([[199.37, 0.0, 133.75], [0.0, 199.37, 113.99], [0.0, 0.0, 1.0]])
    return CameraModel(240, 180, K, np.array([-0.383, 0.189, -0.001, -0.001, 0.0]))


def _batch(camera: CameraModel, omega_cam: np.ndarray, seed: int = 0) -> tuple[Events, int]:
    """15,000 events of a static point scene under a constant rotation (10 ms, integer pixels)."""
    rng = np.random.default_rng(seed)
    t_ref = 10_000_000
    n = int(BATCH * 1.3)
    t = np.sort(rng.integers(0, t_ref, n))
    x, y = rng.uniform(0, camera.width, 400), rng.uniform(0, camera.height, 400)
    z = rng.uniform(1, 10, 400)
    P = np.stack([(x - camera.cx) / camera.fx * z, (y - camera.cy) / camera.fy * z, z], axis=1)
    which = rng.integers(0, 400, n)
    dt = (t_ref - t) * 1e-9
    P_i = np.einsum("nij,nj->ni", so3_exp(omega_cam[None] * dt[:, None]), P[which])
    from evproc.geometry import project_points

    xp, yp, _ = project_points(P_i, camera)
    xi, yi = np.rint(xp), np.rint(yp)
    ok = np.flatnonzero((xi >= 0) & (xi < camera.width) & (yi >= 0) & (yi < camera.height))[:BATCH]
    ev = Events(t[ok].astype(np.int64), xi[ok].astype(np.uint16), yi[ok].astype(np.uint16),
                np.ones(ok.shape[0], np.int8))
    return ev, t_ref


def run(quick: bool = False) -> list[BenchRow]:
    camera = _camera()
    model = comp.WarpModel.from_camera(camera)
    omega = np.array([4.0, -6.0, 3.0])
    events, t_ref = _batch(camera, omega)
    n = len(events)
    depth = np.full(n, 3.0, np.float32)
    v_cam = np.array([0.5, 0.0, 3.0])
    t_imu = np.arange(-20, 3) * 1_000_000 + t_ref
    omega_imu = np.tile(omega, (t_imu.shape[0], 1))
    budget = 0.2 if quick else 1.0
    W, H = model.width, model.height

    def reference() -> None:
        idx = events.y.astype(np.intp)
        idx *= W
        idx += events.x
        np.bincount(idx, minlength=W * H)

    ref_s = best_seconds(reference, budget)
    ref_rate = n / ref_s
    rows = [
        BenchRow("compensation", "reference: np.bincount accumulation, 15k events", ref_rate, "ev/s",
                 reference=None, ratio=None, target=None, paper=None),
    ]

    def method_run(method: str, mode: str):
        def f() -> None:
            prep = comp.prepare(model, events, t_ref)
            rot = comp.event_rotations(mode, t_imu, omega_imu, events.t_ns, t_ref, prep.dt_s)
            res = comp.warp(method, prep, rot, model, eta=1.0, scale=None,
                            depth_event_m=depth if method == "rigid" else None,
                            v_cam_m_s=v_cam if method == "rigid" else None)
            comp.density_metrics(res.x, res.y, W, H)

        return f

    cases = [(m, "mean10") for m in comp.METHODS] + [("rigid", "integrate")]
    for method, mode in cases:
        sec = best_seconds(method_run(method, mode), budget)
        rate = n / sec
        label = f"{method} ({mode}), 15k-event batch"
        ref = f"np.bincount accumulation ({ref_rate / 1e6:.1f} Mev/s)"
        rows.append(BenchRow("compensation", label, rate, "ev/s", reference=ref, ratio=rate / ref_rate,
                             target=TARGET, paper=PAPER))
        rows.append(BenchRow("compensation", label + " time", sec * 1e3, "ms/batch", reference=None,
                             ratio=None, target="<= 0.75 ms/batch", paper="500-1000 ms/batch"))
    return rows
