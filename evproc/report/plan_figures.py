"""Planner figures (matplotlib, Agg): open-loop commands against recorded motion, and closed-loop
trajectories of the planners side by side (the paper's Fig. 7–8). Returns figures; the caller saves."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from evproc.planning import RunResult, Scenario  # noqa: E402

_COLOURS = {"apf-rot": "tab:blue", "apf": "tab:orange", "roll": "tab:green"}


def commands_figure(cols: dict[str, np.ndarray], planner: str, goal_m: Sequence[float]) -> plt.Figure:
    """Commanded velocity and yaw against the recorded ones, clearance and predicted collisions."""
    t = (cols["t_ns"] - cols["t_ns"][0]) * 1e-9 if len(cols["t_ns"]) else np.empty(0)
    fig, axes = plt.subplots(5, 1, figsize=(9, 10), sharex=True)
    for ax, axis in zip(axes[:3], "xyz"):
        ax.plot(t, cols[f"v{axis}_w_m_s"], color="k", lw=1.2, label="recorded")
        ax.plot(t, cols[f"v{axis}_cmd_m_s"], color=_COLOURS.get(planner, "tab:blue"), lw=1.0, label=f"{planner} command")
        ax.set_ylabel(f"v{axis} (m/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"Open-loop replay ({planner}), goal ({', '.join(f'{g:.1f}' for g in goal_m)}) m")
    axes[3].plot(t, np.degrees(cols["yaw_rad"]), color="k", lw=1.2, label="recorded")
    axes[3].plot(t, np.degrees(cols["yaw_cmd_rad"]), color=_COLOURS.get(planner, "tab:blue"), lw=1.0, label="command")
    axes[3].set_ylabel("yaw (deg, W)")
    axes[3].set_ylim(-185, 185)
    axes[3].legend(loc="upper right", fontsize=8)
    axes[3].grid(alpha=0.3)
    axes[4].plot(t, cols["clearance_m"], color="k", lw=1.0, label="clearance")
    coll = cols["collision"].astype(bool)
    if coll.any():
        axes[4].fill_between(t, 0, 1, where=coll, color="tab:red", alpha=0.25,
                             transform=axes[4].get_xaxis_transform(), label="collision predicted")
    axes[4].set_ylabel("clearance (m)")
    axes[4].set_xlabel("time (s)")
    axes[4].legend(loc="upper right", fontsize=8)
    axes[4].grid(alpha=0.3)
    fig.tight_layout()
    return fig


def trajectory_figure(scenario: Scenario, results: Sequence[RunResult]) -> plt.Figure:
    """Top view (x–y) of each planner's path with the obstacles, position and yaw against time."""
    fig = plt.figure(figsize=(13, 6.5))
    gs = fig.add_gridspec(3, 2, width_ratios=[1.1, 1.0])
    top = fig.add_subplot(gs[:, 0])
    pos = [fig.add_subplot(gs[i, 1]) for i in range(2)]
    yaw_ax = fig.add_subplot(gs[2, 1], sharex=pos[0])
    for _, lo, hi in scenario.boxes:
        top.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], color="0.6", alpha=0.6))
    for _, c, r in scenario.spheres:
        top.add_patch(Circle((c[0], c[1]), r, color="0.4", alpha=0.7))
    for res in results:
        col = _COLOURS.get(res.planner, None)
        end = "collision" if res.collision else ("goal" if res.success else "timeout")
        top.plot(res.p_m[:, 0], res.p_m[:, 1], color=col, lw=1.6, label=f"{res.planner} ({end})")
        for b0, vb, tb, rb in res.balls.values():  # each planner had the ball thrown at it
            tt = np.linspace(tb, res.t_s[-1], 50)
            path = b0[None, :] + vb[None, :] * (tt - tb)[:, None]
            top.plot(path[:, 0], path[:, 1], color=col, lw=0.6, ls=":")
            k = int(np.argmin(np.linalg.norm(res.p_m - (b0 + vb * (res.t_s - tb)[:, None]), axis=1)))
            cb = b0 + vb * (res.t_s[k] - tb)
            top.add_patch(Circle((cb[0], cb[1]), rb, fill=False, color=col, lw=1.0))
        pos[0].plot(res.t_s, res.p_m[:, 0], color=col, lw=1.2, label=f"{res.planner} x")
        pos[0].plot(res.t_s, res.p_m[:, 2], color=col, lw=1.0, ls="--", label=f"{res.planner} z")
        pos[1].plot(res.t_s, res.p_m[:, 1], color=col, lw=1.2, label=res.planner)
        yaw_ax.plot(res.t_s, np.degrees(np.unwrap(res.yaw_rad)), color=col, lw=1.2)
    top.plot(*scenario.start_m[:2], "ko", ms=5)
    top.plot(*scenario.goal_m[:2], "k*", ms=10)
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    pts = [np.asarray(scenario.start_m)[None, :2], np.asarray(scenario.goal_m)[None, :2]]
    pts += [r.p_m[:, :2] for r in results if len(r.p_m)]
    pts += [np.array([lo[:2], hi[:2]]) for _, lo, hi in scenario.boxes]
    pts += [np.array([c[:2]]) for _, c, _ in scenario.spheres]
    allp = np.vstack(pts)
    lo_xy, hi_xy = allp.min(axis=0) - 1.5, allp.max(axis=0) + 1.5
    top.set_xlim(lo_xy[0], hi_xy[0])
    top.set_ylim(lo_xy[1], hi_xy[1])
    top.set_aspect("equal", adjustable="box")
    top.grid(alpha=0.3)
    top.legend(loc="lower right", fontsize=8)
    top.set_title(f"{scenario.name}, seed {scenario.seed}: top view (balls: dotted path, circle at closest approach)",
                  fontsize=9)
    pos[0].set_ylabel("x, z (m)")
    pos[0].legend(fontsize=7, ncol=3, loc="upper left")
    pos[1].set_ylabel("y (m)")
    yaw_ax.set_ylabel("yaw (deg)")
    yaw_ax.set_xlabel("time (s)")
    for ax in (*pos, yaw_ax):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
