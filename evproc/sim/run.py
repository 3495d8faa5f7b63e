"""Run a scenario and stream every message to a `LogWriter` in time order (SPEC §2, §7).

Time advances in event-message periods (`events_period_s`). Within a period the event camera is
rendered adaptively, the step chosen so that the fastest image motion (static scene from the last
depth, balls from their relative speed) moves at most `max_px_per_render` px; ESIM turns each pair
of renders into events. The other streams (IMU, odometry, obstacles, depth, camera info, segments)
are generated in 0.1 s chunks and written, in time order, before the events message that closes
their period. Nothing is kept beyond the current chunk, so memory does not grow with duration.

Topics (SPEC §2): /dvs/events, /dvs/camera_info, /dvs/imu, /camera/depth/image_rect_raw,
/camera/depth/camera_info, /tf_static, /ground_truth/odometry, /ground_truth/obstacles,
/ground_truth/event_labels, /ground_truth/segment. Event messages are stamped at the end of their
period; the labels message of each events message carries the same stamp.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from evproc.config import SimConfig
from evproc.errors import EvprocError, UsageError
from evproc.reader_process import can_fork, child_signals, start_blocked
from evproc.sim.camera import (
    DEPTH_CAM_T_BASE_M,
    EVENT_CAM_T_BASE_M,
    IMU_FRAME,
    R_BASE_OPTICAL,
    depth_camera_for,
    mounting_transforms,
    paper_camera,
)
from evproc.sim.esim import EsimParams, EventSimulator, contrast_thresholds
from evproc.sim.imu import ImuParams, ImuSimulator
from evproc.sim.render import FlowBound, Renderer
from evproc.sim.scenarios import get_scenario
from evproc.sim.scene import AisleGeometry, Scene, build_scene
from evproc.sim.trajectory import Trajectory
from evproc.types import (
    CameraModel,
    LABEL_NOISE,
    DepthFrame,
    Events,
    ImuSample,
    Obstacle,
    ObstacleSet,
    Odometry,
    Segment,
)

logger = logging.getLogger(__name__)

TOPIC_EVENTS = "/dvs/events"
TOPIC_CAMERA_INFO = "/dvs/camera_info"
TOPIC_IMU = "/dvs/imu"
TOPIC_DEPTH = "/camera/depth/image_rect_raw"
TOPIC_DEPTH_INFO = "/camera/depth/camera_info"
TOPIC_ODOMETRY = "/ground_truth/odometry"
TOPIC_OBSTACLES = "/ground_truth/obstacles"
TOPIC_LABELS = "/ground_truth/event_labels"
TOPIC_SEGMENT = "/ground_truth/segment"
CAMERA_INFO_PERIOD_S = 1.0
CHUNK_S = 0.1


class Writer(Protocol):
    def write_events(self, topic: str, stamp_ns: int, frame_id: str, width: int, height: int, events: Events) -> None: ...
    def write_labels(self, topic: str, stamp_ns: int, frame_id: str, labels: np.ndarray) -> None: ...
    def write_imu(self, topic: str, sample: ImuSample) -> None: ...
    def write_depth(self, topic: str, frame: DepthFrame) -> None: ...
    def write_camera_info(self, topic: str, t_ns: int, camera: CameraModel) -> None: ...
    def write_tf_static(self, t_ns: int, transforms: list[Any]) -> None: ...
    def write_odometry(self, topic: str, odom: Odometry) -> None: ...
    def write_obstacles(self, topic: str, obstacles: ObstacleSet) -> None: ...
    def write_segment(self, topic: str, segment: Segment) -> None: ...


@dataclass
class SimSummary:
    """What a run produced; `segment_events` / `segment_s`: events and seconds per motion segment."""

    scenario: str
    seed: int
    duration_s: float
    n_events: int = 0
    n_noise_events: int = 0
    n_renders: int = 0
    n_depth_frames: int = 0
    n_imu: int = 0
    segment_events: dict[str, int] = field(default_factory=dict)
    segment_s: dict[str, float] = field(default_factory=dict)
    ball_radii_m: list[float] = field(default_factory=list)


def _camera_pose(R_wb: np.ndarray, p_wb: np.ndarray, t_base: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    return R_wb @ R_BASE_OPTICAL, p_wb + R_wb @ np.array(t_base)


class _Streams:
    """Generates the non-event messages of one chunk as (t_ns, order, writer call)."""

    def __init__(self, cfg: SimConfig, traj: Trajectory, scene: Scene, depth_renderer: Renderer,
                 depth_camera: CameraModel, event_camera: CameraModel, imu: ImuSimulator,
                 depth_rng: np.random.Generator, t_base_ns: int, end_ns: int, summary: SimSummary) -> None:
        self.cfg, self.traj, self.scene = cfg, traj, scene
        self.depth_renderer, self.depth_camera, self.event_camera = depth_renderer, depth_camera, event_camera
        self.imu, self.depth_rng = imu, depth_rng
        self.t_base_ns, self.end_ns = t_base_ns, end_ns
        self.summary = summary

    @staticmethod
    def _ticks(rate_hz: float, lo_ns: int, hi_ns: int) -> np.ndarray:
        """Sample times k/rate (ns, relative) in [lo, hi)."""
        k0 = int(np.ceil(lo_ns * rate_hz / 1e9 - 1e-9))
        k1 = int(np.ceil(hi_ns * rate_hz / 1e9 - 1e-9))
        return np.rint(np.arange(k0, k1) * (1e9 / rate_hz)).astype(np.int64)

    def chunk(self, lo_ns: int, hi_ns: int, w: Writer) -> list[tuple[int, int, Callable[[], None]]]:
        cfg, base = self.cfg, self.t_base_ns
        hi_ns = min(hi_ns, self.end_ns + 1)
        out: list[tuple[int, int, Callable[[], None]]] = []
        t_imu = self._ticks(cfg.imu_rate_hz, lo_ns, hi_ns)
        if t_imu.size:
            st = self.traj.state(t_imu * 1e-9)
            omega, accel = self.imu.measure(st)
            for i, t in enumerate(t_imu):
                s = ImuSample(int(base + t), IMU_FRAME, omega[i], accel[i])
                out.append((int(t), 1, lambda s=s: w.write_imu(TOPIC_IMU, s)))
            self.summary.n_imu += int(t_imu.size)
        t_odo = self._ticks(cfg.odometry_rate_hz, lo_ns, hi_ns)
        if t_odo.size:
            st = self.traj.state(t_odo * 1e-9)
            for i, t in enumerate(t_odo):
                od = Odometry(int(base + t), st.p_world_m[i], st.R_world_body[i], st.v_world_m_s[i], st.omega_body[i])
                out.append((int(t), 2, lambda od=od: w.write_odometry(TOPIC_ODOMETRY, od)))
        for t in self._ticks(cfg.obstacles_rate_hz, lo_ns, hi_ns):
            ts = t * 1e-9
            obs = ObstacleSet(int(base + t), tuple(Obstacle(b.id, b.position(ts), b.radius_m) for b in self.scene.balls))
            out.append((int(t), 3, lambda obs=obs: w.write_obstacles(TOPIC_OBSTACLES, obs)))
        for t in self._ticks(cfg.depth_rate_hz, lo_ns, hi_ns):
            frame = self._depth_frame(int(t))
            tt = int(base + t)
            out.append((int(t), 4, lambda tt=tt: w.write_camera_info(TOPIC_DEPTH_INFO, tt, self.depth_camera)))
            out.append((int(t), 5, lambda frame=frame: w.write_depth(TOPIC_DEPTH, frame)))
            self.summary.n_depth_frames += 1
        for t in self._ticks(1.0 / CAMERA_INFO_PERIOD_S, lo_ns, hi_ns):
            tt = int(base + t)
            out.append((int(t), 0, lambda tt=tt: w.write_camera_info(TOPIC_CAMERA_INFO, tt, self.event_camera)))
        for start_s, name in self.traj.segments:
            t = int(round(start_s * 1e9))
            if lo_ns <= t < hi_ns:
                seg = Segment(int(base + t), name)
                out.append((t, 0, lambda seg=seg: w.write_segment(TOPIC_SEGMENT, seg)))
        out.sort(key=lambda item: (item[0], item[1]))
        return out

    def _depth_frame(self, t_ns: int) -> DepthFrame:
        cfg, cam = self.cfg, self.depth_camera
        p, R = self.traj.pose(np.array([t_ns * 1e-9]))
        R_wc, p_wc = _camera_pose(R[0], p[0], DEPTH_CAM_T_BASE_M)
        depth = self.depth_renderer.render(t_ns * 1e-9, R_wc, p_wc, intensity=False).depth_m.astype(np.float32)
        noise = self.depth_rng.standard_normal(depth.shape, np.float32)
        if cfg.depth_noise_quad_per_m > 0:  # σ = rel·z + quad·z² (a stereo camera's)
            with np.errstate(invalid="ignore"):  # (no surface: inf)
                rel = np.float32(cfg.depth_noise_rel) + np.float32(cfg.depth_noise_quad_per_m) * depth
            depth = depth * (1.0 + rel * noise)
        else:
            depth = depth * (1.0 + np.float32(cfg.depth_noise_rel) * noise)
        depth[~((depth >= cfg.depth_min_m) & (depth <= cfg.depth_max_m))] = np.nan
        return DepthFrame(int(self.t_base_ns + t_ns), cam.frame_id, depth.reshape(cam.height, cam.width))


N_BANDS = 2
"""The event camera is split into this many bands of rows, each rendered and simulated by its own
process (or in turn, without processes): fixed, so the output does not depend on the process count."""


class _Band:
    """Rows [row0, row1) of the event camera: their renderer, ESIM state and last labels."""

    def __init__(self, scene: Scene, cam: CameraModel, traj: Trajectory, row0: int, row1: int, params: EsimParams,
                 c_pos: np.ndarray, c_neg: np.ndarray, rng: np.random.Generator) -> None:
        pix = np.arange(row0 * cam.width, row1 * cam.width)
        self.row0 = row0
        self.traj = traj
        self.renderer = Renderer(scene, cam, pixels=pix)
        self.esim = EventSimulator(cam.width, row1 - row0, params, rng, c_pos[pix], c_neg[pix])
        ren = self._render(0)
        self.esim.reset(ren.log_intensity, 0)
        self.label_prev = ren.label

    def _render(self, t_ns: int) -> Any:
        p, R = self.traj.pose(np.array([t_ns * 1e-9]))
        R_wc, p_wc = _camera_pose(R[0], p[0], EVENT_CAM_T_BASE_M)
        return self.renderer.render(t_ns * 1e-9, R_wc, p_wc)

    def run(self, block: list[tuple[int, int, list[int]]]) -> list[tuple[np.ndarray, ...]]:
        """Events (t, x, y, p, label), time-sorted, of each message of the block (times relative)."""
        out = []
        for _, _, times in block:
            parts = []
            for t in times:
                ren = self._render(t)
                parts.append(self.esim.step(ren.log_intensity, t, self.label_prev, ren.label))
                self.label_prev = ren.label
            ev = tuple(np.concatenate([q[i] for q in parts]) for i in range(5)) if parts else _no_events()
            out.append((ev[0], ev[1], (ev[2] + self.row0).astype(np.uint16), ev[3], ev[4]))
        return out


def _no_events() -> tuple[np.ndarray, ...]:
    return (np.empty(0, np.int64), np.empty(0, np.uint16), np.empty(0, np.uint16), np.empty(0, np.int8),
            np.empty(0, np.uint16))


def _band_loop(band: _Band, conn: Any) -> None:
    """Body of a band process: blocks in, events out, until None."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the CLI's handler, inherited by the fork
    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C: ends quietly (below)
    child_signals()  # (blocked by `start_blocked` until here)
    try:
        while True:
            block = conn.recv()
            if block is None:
                break
            try:
                conn.send(("ok", band.run(block)))
            except Exception as exc:  # reported to the parent, which raises
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
                break
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass


def _schedule(cfg: SimConfig, traj: Trajectory, bound: FlowBound, end_ns: int, period_ns: int,
              dt_min_ns: int, dt_cap_ns: int) -> Iterator[tuple[int, int, list[int]]]:
    """Event messages (start, end, render times in (start, end]) with the adaptive render rate."""
    t_bc = np.array(EVENT_CAM_T_BASE_M)

    def flow_at(t_ns: int) -> float:
        st = traj.state(np.array([t_ns * 1e-9]))
        R_wb, w_b = st.R_world_body[0], st.omega_body[0]
        R_wc = R_wb @ R_BASE_OPTICAL
        p_wc = st.p_world_m[0] + R_wb @ t_bc
        v_wc = st.v_world_m_s[0] + R_wb @ np.cross(w_b, t_bc)
        return bound.max_flow_px_s(t_ns * 1e-9, R_wc, p_wc, v_wc, R_BASE_OPTICAL.T @ w_b)

    t_now, flow, msg_start = 0, flow_at(0), 0
    while msg_start < end_ns:
        msg_end = min(msg_start + period_ns, end_ns)
        times = []
        while t_now < msg_end:
            dt = int(np.clip(cfg.max_px_per_render / max(flow, 1e-9) * 1e9, dt_min_ns, dt_cap_ns))
            t_now = min(t_now + dt, msg_end)
            times.append(t_now)
            flow = flow_at(t_now)
        yield msg_start, msg_end, times
        msg_start = msg_end


def _blocks(schedule: Iterator[tuple[int, int, list[int]]], renders: int = 12, messages: int = 10
            ) -> Iterator[list[tuple[int, int, list[int]]]]:
    block: list[tuple[int, int, list[int]]] = []
    n = 0
    for item in schedule:
        block.append(item)
        n += len(item[2])
        if n >= renders or len(block) >= messages:
            yield block
            block, n = [], 0
    if block:
        yield block


def default_workers() -> int:
    """Band processes: N_BANDS on a machine with 2 cores or more, else 0 (everything here)."""
    return N_BANDS if (os.cpu_count() or 1) >= 2 else 0


def simulate(scenario: str, writer: Writer, duration_s: float | None = None, seed: int = 0,
             cfg: SimConfig | None = None, camera: CameraModel | None = None,
             progress: Callable[[float], None] | None = None, workers: int | None = None) -> SimSummary:
    """Generate `scenario` for `duration_s` (default: the scenario's) and write it to `writer`.

    `workers`: 0 renders and simulates the event camera in this process, else one process per band
    of rows (default `default_workers()`), forked only where that is safe (`reader_process.can_fork`:
    Linux, no other threads in this process; else everything here: a band forked beside another
    thread can deadlock on a lock that thread held, as OpenCV's did in a test run). The output does
    not depend on it: the bands and the render schedule are fixed and each band has its own seeded
    state.
    """
    cfg = cfg or SimConfig()
    spec = get_scenario(scenario)
    duration = spec.default_duration_s if duration_s is None else float(duration_s)
    if not (0 < duration <= 3600):
        raise UsageError(f"duration must be in (0, 3600] s, got {duration}")
    if seed < 0:
        raise UsageError(f"seed must be >= 0, got {seed}")
    setup = spec.build(seed, duration, cfg)
    traj = setup.trajectory
    scene = build_scene(AisleGeometry(), seed, setup.balls, cfg.flicker_hz, cfg.flicker_amplitude)
    cam = camera or paper_camera()
    depth_cam = depth_camera_for(cam)
    depth_renderer = Renderer(scene, depth_cam, intensity=False)
    bound = FlowBound(scene, cam)
    ss = np.random.SeedSequence([seed, 0xE5])
    rng_esim, rng_imu, rng_depth, *rng_bands = (np.random.default_rng(s) for s in ss.spawn(3 + N_BANDS))
    params = EsimParams(cfg.contrast_threshold, cfg.contrast_sigma, 0.05, int(round(cfg.refractory_s * 1e9)),
                        cfg.noise_rate_hz)
    c_pos, c_neg = contrast_thresholds(cam.width * cam.height, params, rng_esim)
    edges = np.linspace(0, cam.height, N_BANDS + 1).round().astype(int)
    imu = ImuSimulator(ImuParams.from_config(cfg), rng_imu)
    summary = SimSummary(scenario, seed, duration, ball_radii_m=[b.radius_m for b in scene.balls])
    base = int(cfg.start_time_ns)
    end_ns = int(round(duration * 1e9))
    period_ns = max(1, int(round(cfg.events_period_s * 1e9)))
    streams = _Streams(cfg, traj, scene, depth_renderer, depth_cam, cam, imu, rng_depth, base, end_ns, summary)
    dt_cap_ns = int(round(cfg.max_render_dt_s * 1e9))
    if cfg.flicker_amplitude > 0:
        dt_cap_ns = min(dt_cap_ns, int(1e9 / (20 * cfg.flicker_hz)))
    dt_min_ns = max(1000, int(round(cfg.min_render_dt_s * 1e9)))

    writer.write_tf_static(base, mounting_transforms())
    bands = [_Band(scene, cam, traj, int(edges[i]), int(edges[i + 1]), params, c_pos, c_neg, rng_bands[i])
             for i in range(N_BANDS)]
    summary.n_renders = 1
    blocks = _blocks(_schedule(cfg, traj, bound, end_ns, period_ns, dt_min_ns, dt_cap_ns))
    n_workers = default_workers() if workers is None else int(workers)
    procs: list[tuple[Any, Any]] = []
    if n_workers > 0 and can_fork():  # (forking beside other threads can deadlock a band: then all here)
        ctx = multiprocessing.get_context("fork")
        for band in bands:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_band_loop, args=(band, child), daemon=True)
            start_blocked(proc)  # (a SIGTERM or Ctrl-C before the band's handlers ran the CLI's there)
            child.close()
            procs.append((proc, parent))

    def receive(conn: Any) -> list[tuple[np.ndarray, ...]]:
        try:
            status, data = conn.recv()
        except EOFError:
            raise EvprocError("a simulator process ended unexpectedly") from None
        if status != "ok":
            raise EvprocError(f"simulator process failed: {data}")
        return data

    def rendered() -> Iterator[tuple[list[tuple[int, int, list[int]]], list[list[tuple[np.ndarray, ...]]]]]:
        if not procs:
            for blk in blocks:
                yield blk, [band.run(blk) for band in bands]
            return
        in_flight: deque[list[tuple[int, int, list[int]]]] = deque()
        for blk in blocks:
            for _, conn in procs:
                conn.send(blk)
            in_flight.append(blk)
            if len(in_flight) > 2:
                yield in_flight.popleft(), [receive(conn) for _, conn in procs]
        while in_flight:
            yield in_flight.popleft(), [receive(conn) for _, conn in procs]

    pending: list[tuple[int, int, Callable[[], None]]] = []
    pi = 0
    chunk_hi = 0
    frame_id = cam.frame_id
    chunk_ns = int(CHUNK_S * 1e9)
    try:
        for blk, per_band in rendered():
            for k, (msg_start, msg_end, times) in enumerate(blk):
                summary.n_renders += len(times)
                # the other streams up to and including msg_end
                while chunk_hi <= msg_end:
                    pending = pending[pi:] + streams.chunk(chunk_hi, chunk_hi + chunk_ns, writer)
                    pi = 0
                    chunk_hi += chunk_ns
                while pi < len(pending) and pending[pi][0] <= msg_end:
                    pending[pi][2]()
                    pi += 1
                cols = [np.concatenate([band[k][i] for band in per_band]) for i in range(5)]
                order = np.argsort(cols[0], kind="stable")
                t_ev, x_ev, y_ev, p_ev, labels = (c.take(order) for c in cols)
                ev = Events(t_ev + base, x_ev, y_ev, p_ev)
                writer.write_events(TOPIC_EVENTS, base + msg_end, frame_id, cam.width, cam.height, ev)
                writer.write_labels(TOPIC_LABELS, base + msg_end, frame_id, labels)
                n = len(ev)
                summary.n_events += n
                summary.n_noise_events += int(np.count_nonzero(labels == LABEL_NOISE))
                seg = traj.segment_at((msg_start + msg_end) * 0.5e-9)
                summary.segment_events[seg] = summary.segment_events.get(seg, 0) + n
                summary.segment_s[seg] = summary.segment_s.get(seg, 0.0) + (msg_end - msg_start) * 1e-9
                if progress is not None and (msg_end // period_ns) % 50 == 0:
                    progress(msg_end / end_ns)
    finally:
        for _proc, conn in procs:
            with contextlib.suppress(OSError, BrokenPipeError):
                conn.send(None)
        for proc, conn in procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
            conn.close()
    while pi < len(pending) and pending[pi][0] <= end_ns:
        pending[pi][2]()
        pi += 1
    logger.info("%s: %d renders, %d events, %d depth frames", scenario, summary.n_renders, summary.n_events,
                summary.n_depth_frames)
    return summary
