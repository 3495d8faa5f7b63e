"""Compensation figures: the warped event images of each method side by side (the left half of the
paper's Fig. 4). matplotlib (an Agg canvas, no pyplot state) is imported inside the functions."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def count_images(results: Mapping[str, Any], width: int, height: int) -> dict[str, np.ndarray]:
    """Warp results (`method → WarpResult` or `(WarpResult, metrics)`) → H×W event-count images,
    each event at its warped position rounded to the nearest pixel (the density's image)."""
    from evproc.compensation import count_image

    out = {}
    for m, r in results.items():
        res = r[0] if isinstance(r, tuple) else r
        counts, _ = count_image(res.x, res.y, width, height)
        out[m] = counts.reshape(height, width)
    return out


def compensation_figure(
    images: Mapping[str, np.ndarray], densities: Mapping[str, float], title: str
) -> Any:
    """One panel per method (same grey scale, clipped at the 99.5th percentile of all counts), titled
    with its density. Returns a matplotlib `Figure` on an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    methods = list(images)
    h, w = next(iter(images.values())).shape
    nz = np.concatenate([img[img > 0].ravel() for img in images.values()] or [np.zeros(1)])
    vmax = float(np.percentile(nz, 99.5)) if nz.size else 1.0
    panel_w = 3.2
    fig = Figure(figsize=(panel_w * len(methods), panel_w * h / w + 0.8), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(methods), squeeze=False)[0]
    for ax, m in zip(axes, methods, strict=True):
        ax.imshow(images[m], cmap="gray_r", vmin=0, vmax=max(vmax, 1.0), interpolation="nearest")
        d = densities.get(m, float("nan"))
        ax.set_title(f"{m}\ndensity {d:.3f}" if np.isfinite(d) else m, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


def save_png(fig: Any, path: str | Path) -> None:
    """Write a figure made by `compensation_figure` as PNG (the caller handles atomicity)."""
    fig.savefig(path, format="png")
