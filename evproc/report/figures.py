"""Report figures from arrays (matplotlib on an Agg canvas, imported inside the functions):
the UAV's trajectory, position and orientation against time (the paper's Fig. 7a–c), density per
method and segment (Table 1 as bars), runtime per stage (Section 5.3)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def rpy_deg(R_world_body: np.ndarray) -> np.ndarray:
    """(N,3,3) rotations → (N,3) roll, pitch, yaw in degrees (ZYX, REP 103)."""
    R = np.asarray(R_world_body)
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.degrees(np.stack([roll, pitch, yaw], axis=1))


def trajectory_figure(t_s: np.ndarray, p_world_m: np.ndarray, R_world_body: np.ndarray,
                      obstacles: Mapping[int, tuple[np.ndarray, np.ndarray]] | None = None, title: str = "") -> Any:  # fmt: skip
    """Fig. 7a–c: 3D path (with obstacle paths), position and roll/pitch/yaw against time."""
    fig = _figure(13, 4.2)
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    ax3.plot(p_world_m[:, 0], p_world_m[:, 1], p_world_m[:, 2], label="UAV", color="tab:blue")
    for oid, (_t, c) in (obstacles or {}).items():
        ax3.plot(c[:, 0], c[:, 1], c[:, 2], ls=":", color="tab:red", label=f"obstacle {oid}")
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title("(a) trajectory in W", fontsize=9)
    ax3.legend(fontsize=7, loc="upper left")
    ax = fig.add_subplot(1, 3, 2)
    for k, name in enumerate("xyz"):
        ax.plot(t_s, p_world_m[:, k], label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.set_title("(b) position", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(1, 3, 3)
    for k, name in enumerate(("roll", "pitch", "yaw")):
        ax.plot(t_s, rpy_deg(R_world_body)[:, k], label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (deg)")
    ax.set_title("(c) orientation", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def density_figure(table: Sequence[Mapping[str, object]], methods: Sequence[str], title: str = "") -> Any:
    """Table 1 as grouped bars: mean density per segment (rows of `density_table`) and method."""
    rows = [r for r in table if r.get("segment") != "all"]
    fig = _figure(max(6.0, 1.1 * len(rows) + 2), 3.6)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(rows))
    for k, m in enumerate(methods):
        vals = [float(r.get(m, np.nan) if r.get(m) is not None else np.nan) for r in rows]
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, vals, width, label=m)
    ax.set_xticks(x, [str(r["segment"]) for r in rows], rotation=20, fontsize=8)
    ax.set_ylabel("pixel event density (events / pixel hit)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(title or "density per method and motion segment", fontsize=9)
    fig.tight_layout()
    return fig


def runtime_figure(stages: Mapping[str, float], title: str = "") -> Any:
    """Horizontal bars: wall time per stage (s)."""
    fig = _figure(6.5, 0.45 * len(stages) + 1.2)
    ax = fig.add_subplot(1, 1, 1)
    names = list(stages)
    ax.barh(names, [stages[n] for n in names], color="tab:gray")
    ax.invert_yaxis()
    ax.set_xlabel("wall time (s)")
    ax.grid(alpha=0.3, axis="x")
    ax.set_title(title or "runtime per stage", fontsize=9)
    fig.tight_layout()
    return fig
