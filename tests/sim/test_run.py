"""Simulated logs end to end: streams, labels against ground truth, gyro against odometry,
determinism, formats (SPEC §2, §7)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from evproc.config import SimConfig
from evproc.io.reader import open_log
from evproc.sim.run import simulate
from evproc.sim.trajectory import so3_log

from .conftest import small_camera


def _exp(w: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if a < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(a) / a * K + (1 - np.cos(a)) / a**2 * K @ K


def _read(path: Path, kinds: set[str]) -> dict[str, list]:
    out: dict[str, list] = {k: [] for k in kinds}
    with open_log(path) as log:
        for kind, item in log.iter_streams(kinds):
            out[kind].append(item)
    return out


def test_all_streams_of_spec_section_2_are_found(small_log) -> None:
    path, summary = small_log
    with open_log(path) as log:
        assert all(log.streams[k] for k in ("events", "imu", "depth", "camera_info", "depth_camera_info", "odometry",
                                            "obstacles", "event_labels", "segments"))
        assert log.camera is not None and log.camera.width == 64
        assert log.imu_frame == "imu_link" and log.events_frame == "dvs_optical_frame"
        tf = log.tf.lookup("base_link", "dvs_optical_frame")
        np.testing.assert_allclose(tf.t, [0.1, 0, 0])
        np.testing.assert_allclose(tf.R @ [0, 0, 1], [1, 0, 0])  # optical z = body x (forward)
        np.testing.assert_allclose(log.tf.lookup("base_link", "depth_optical_frame").t, [0.1, 0, -0.03])
    data = _read(path, {"events", "event_labels", "depth", "imu"})
    assert len(data["events"]) == len(data["event_labels"]) == 500  # 2 ms messages over 1 s
    assert all(len(e.events) == len(lab.labels) for e, lab in zip(data["events"], data["event_labels"]))
    assert len(data["imu"]) == 1001 and len(data["depth"]) == 61
    n = sum(len(e.events) for e in data["events"])
    assert n == summary.n_events > 10_000
    d = np.concatenate([f.depth_m.ravel() for f in data["depth"]])
    ok = d[np.isfinite(d)]
    assert ok.min() >= 0.5 and ok.max() <= 18.0 and np.isnan(d).any()  # the end wall is beyond 18 m


def test_ball_labelled_events_lie_on_the_balls_projected_disc(small_log) -> None:
    path, _ = small_log
    data = _read(path, {"events", "event_labels", "odometry", "obstacles"})
    with open_log(path) as log:
        cam = log.camera
        tf = log.tf.lookup("base_link", "dvs_optical_frame")
    ev_t = np.concatenate([c.events.t_ns for c in data["events"]])
    ev_x = np.concatenate([c.events.x for c in data["events"]])
    ev_y = np.concatenate([c.events.y for c in data["events"]])
    lab = np.concatenate([lb.labels for lb in data["event_labels"]])
    sel = np.flatnonzero(lab == 1)
    assert sel.size > 200
    sel = sel[np.linspace(0, sel.size - 1, 400).astype(int)]
    od_t = np.array([o.t_ns for o in data["odometry"]])
    ob_t = np.array([o.t_ns for o in data["obstacles"]])
    ob_c = np.array([[b.centre_world_m for b in o.obstacles if b.id == 1][0] for o in data["obstacles"]])
    radius = [b.radius_m for b in data["obstacles"][0].obstacles if b.id == 1][0]
    pix = np.stack([ev_x[sel], ev_y[sel]], axis=1).astype(float)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(pix.reshape(-1, 1, 2), cam.K, cam.D, None, None, None, crit).reshape(-1, 2)
    xy1 = cv2.undistortPoints((pix + [1.0, 0]).reshape(-1, 1, 2), cam.K, cam.D, None, None, None, crit).reshape(-1, 2)
    excess_px = []
    for i, e in enumerate(sel):
        t = ev_t[e]
        k = int(np.clip(np.searchsorted(od_t, t) - 1, 0, len(od_t) - 2))
        a = (t - od_t[k]) / (od_t[k + 1] - od_t[k])
        o0, o1 = data["odometry"][k], data["odometry"][k + 1]
        R_wb = o0.R_world_body @ _exp(a * so3_log((o0.R_world_body.T @ o1.R_world_body)[None])[0])
        p_wb = (1 - a) * o0.p_world_m + a * o1.p_world_m
        R_wc, p_wc = R_wb @ tf.R, p_wb + R_wb @ tf.t
        j = int(np.clip(np.searchsorted(ob_t, t) - 1, 0, len(ob_t) - 2))
        b = (t - ob_t[j]) / (ob_t[j + 1] - ob_t[j])
        c_w = (1 - b) * ob_c[j] + b * ob_c[j + 1]
        c_c = R_wc.T @ (c_w - p_wc)
        d = np.linalg.norm(c_c)
        ray = np.array([xy[i, 0], xy[i, 1], 1.0])
        theta = np.arccos(np.clip(ray @ c_c / (np.linalg.norm(ray) * d), -1, 1))
        alpha = np.arcsin(min(1.0, radius / d))
        ray1 = np.array([xy1[i, 0], xy1[i, 1], 1.0])
        px = np.arccos(np.clip(ray @ ray1 / (np.linalg.norm(ray) * np.linalg.norm(ray1)), -1, 1))
        excess_px.append((theta - alpha) / px)
    excess_px = np.array(excess_px)
    assert np.all(excess_px <= 1.0), f"worst {excess_px.max():.2f} px outside the disc"


def test_gyro_integrated_over_the_log_matches_ground_truth(small_log) -> None:
    path, _ = small_log
    data = _read(path, {"imu", "odometry"})
    imu, odo = data["imu"], data["odometry"]
    assert [s.t_ns for s in imu] == [o.t_ns for o in odo]  # both at 1 kHz on the same ticks
    R = odo[0].R_world_body.copy()
    err = []
    for k in range(len(imu) - 1):
        dt = (imu[k + 1].t_ns - imu[k].t_ns) * 1e-9
        R = R @ _exp(0.5 * (imu[k].omega_imu + imu[k + 1].omega_imu) * dt)  # imu_link = base_link axes
        err.append(np.linalg.norm(so3_log((odo[k + 1].R_world_body.T @ R)[None])[0]))
    cfg = SimConfig()
    bound = 4 * cfg.gyro_bias_sigma * np.sqrt(3) * 1.0 + 3 * cfg.gyro_noise_density * np.sqrt(3 * 1.0)
    assert max(err) < bound
    swing = max(np.linalg.norm(so3_log((odo[0].R_world_body.T @ o.R_world_body)[None])[0]) for o in odo)
    assert swing > 5 * bound  # aggressive-ball rotates: a sign/frame error would be caught
    accel = np.array([s.accel_imu for s in imu[:200]])  # hover: +g up
    assert np.mean(accel[:, 2]) == pytest.approx(9.81, abs=0.3)


class _Hash:
    """A writer that only hashes the events and labels."""

    def __init__(self) -> None:
        self.h = hashlib.sha256()

    def write_events(self, topic, stamp_ns, frame_id, width, height, events) -> None:
        for a in (events.t_ns, events.x, events.y, events.p):
            self.h.update(a.tobytes())

    def write_labels(self, topic, stamp_ns, frame_id, labels) -> None:
        self.h.update(labels.tobytes())

    def __getattr__(self, name):
        return lambda *a, **k: None


def _digest(seed: int, workers: int) -> str:
    w = _Hash()
    simulate("two-balls", w, duration_s=0.25, seed=seed, camera=small_camera(), workers=workers)
    return w.h.hexdigest()


@pytest.mark.fork_first  # (band processes are forked only while this process has no other thread)
def test_same_seed_same_events_whatever_the_process_count() -> None:
    a = _digest(1, 0)
    assert a == _digest(1, 0)
    assert a == _digest(1, 2)
    assert a != _digest(2, 0)


def test_bands_are_not_forked_beside_another_thread(monkeypatch) -> None:
    """With another thread alive, `simulate` renders every band here (a forked band could deadlock
    on a lock that thread held), with the same events."""
    import multiprocessing
    import threading

    want = _digest(1, 0)
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:
        def no_fork(*args, **kwargs):
            raise AssertionError("forked beside another thread")

        monkeypatch.setattr(multiprocessing, "get_context", no_fork)
        assert _digest(1, 2) == want
    finally:
        stop.set()
        other.join()


def _camera_yaml(tmp_path: Path) -> Path:
    cam = small_camera()
    p = tmp_path / "cam.yaml"
    p.write_text(yaml.safe_dump({"width": cam.width, "height": cam.height, "K": cam.K.ravel().tolist(), "D": cam.D.tolist()}))
    return p


@pytest.mark.parametrize("fmt,name", [("rosbag1", "x.bag"), ("rosbag2", "x_bag"), ("mcap", "x.mcap")])
def test_cli_writes_logs_that_rosbags_and_mcap_open(tmp_path: Path, fmt: str, name: str) -> None:
    from evproc.cli.simulate import simulate as cmd

    out = tmp_path / name
    res = CliRunner().invoke(cmd, ["--scenario", "ball", "--duration", "0.05", "--seed", "4", "--format", fmt,
                                   "--out", str(out), "--camera", str(_camera_yaml(tmp_path))])
    assert res.exit_code == 0, res.output
    topics: dict[str, int] = {}
    if fmt == "mcap":
        from mcap.reader import make_reader

        with out.open("rb") as f:
            for _, channel, _ in make_reader(f).iter_messages():
                topics[channel.topic] = topics.get(channel.topic, 0) + 1
    else:
        from rosbags.highlevel import AnyReader

        with AnyReader([out]) as reader:
            for conn, _, raw in reader.messages():
                topics[conn.topic] = topics.get(conn.topic, 0) + 1
                if conn.topic == "/dvs/imu":
                    msg = reader.deserialize(raw, conn.msgtype)
                    assert msg.header.frame_id == "imu_link"
    assert topics["/dvs/events"] == topics["/ground_truth/event_labels"] == 25
    assert topics["/dvs/imu"] == 51 and topics["/tf_static"] == 1 and topics["/ground_truth/segment"] == 1
    assert {"/camera/depth/image_rect_raw", "/camera/depth/camera_info", "/dvs/camera_info", "/ground_truth/odometry",
            "/ground_truth/obstacles"} <= set(topics)
    again = CliRunner().invoke(cmd, ["--scenario", "ball", "--duration", "0.05", "--format", fmt, "--out", str(out)])
    assert again.exit_code != 0  # no clobbering without --force


def test_cli_lists_scenarios() -> None:
    from evproc.cli.simulate import simulate as cmd

    res = CliRunner().invoke(cmd, ["--list"])
    assert res.exit_code == 0
    names = [line.split()[0] for line in res.output.splitlines()]
    assert names == ["sequences", "ball", "two-balls", "static", "aggressive-ball"]


@pytest.mark.fork_first
def test_band_processes_start_with_sigterm_and_sigint_blocked(monkeypatch) -> None:
    """A band is forked with SIGTERM and SIGINT blocked (before, a signal in its first moments ran
    the CLI's handler there) and lets them in once its own handlers are set; this process's mask is
    restored. Each band writes its mask at entry and in its first block to a pipe."""
    import os
    import signal

    import evproc.sim.run as run

    rfd, wfd = os.pipe()

    def code() -> bytes:
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
        return b"".join(b"T" if s == signal.SIGTERM else b"I" if s == signal.SIGINT else b"" for s in sorted(blocked))

    band_loop, band_run = run._band_loop, run._Band.run
    first: list[bool] = []

    def loop(band, conn):
        os.write(wfd, b"<" + code() + b">")
        band_loop(band, conn)

    def run_block(self, block):
        if not first:
            first.append(True)
            os.write(wfd, b"[" + code() + b"]")
        return band_run(self, block)

    monkeypatch.setattr(run, "_band_loop", loop)
    monkeypatch.setattr(run._Band, "run", run_block)
    before = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    try:
        assert _digest(1, 2) == _digest(1, 0)
    finally:
        os.close(wfd)
    got = b""
    while chunk := os.read(rfd, 1024):
        got += chunk
    os.close(rfd)
    n_bands = run.N_BANDS
    assert got.count(b"<IT>") == n_bands and got.count(b"[]") == n_bands + 1  # (+1: the run here)
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == before


def test_depth_noise_grows_with_z_squared_when_asked() -> None:
    """`depth_noise_quad_per_m` q: relative std rel + q·z (a stereo camera's z² error); q = 0 leaves
    the noise of SPEC §7 (rel alone) as it was, draw for draw."""
    from types import SimpleNamespace

    from evproc.sim.run import SimSummary, _Streams
    from evproc.types import CameraModel

    cam = CameraModel(200, 100, np.array([[100.0, 0, 100], [0, 100.0, 50], [0, 0, 1]]), np.zeros(5), "plumb_bob", "d")

    def frames(z_m: float, q: float, seed: int = 0) -> np.ndarray:
        cfg = SimConfig(depth_noise_rel=0.002, depth_noise_quad_per_m=q, depth_max_m=40.0)
        render = SimpleNamespace(render=lambda *a, **k: SimpleNamespace(depth_m=np.full(cam.width * cam.height, z_m)))
        traj = SimpleNamespace(pose=lambda t: (np.zeros((1, 3)), np.eye(3)[None]))
        s = _Streams(cfg, traj, None, render, cam, cam, None, np.random.default_rng(seed), 0, 10**9,
                     SimSummary("static", 0, 1.0))
        return s._depth_frame(0).depth_m

    for z in (4.0, 16.0):
        rel_std = float(np.std(frames(z, 0.004) / z - 1.0))
        assert rel_std == pytest.approx(0.002 + 0.004 * z, rel=0.03)
    plain = frames(8.0, 0.0, seed=5)
    expected = (np.float32(8.0) * (1.0 + np.float32(0.002) * np.random.default_rng(5).standard_normal(
        plain.size, np.float32))).reshape(plain.shape)
    np.testing.assert_array_equal(plain, expected)
