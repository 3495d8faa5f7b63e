"""ESIM event model (Rebecq et al., CoRL 2018) with a refractory period and background noise (SPEC §7).

Per pixel: a reference log intensity `ref` (the level of the last crossing). Between two renders
(t0, L0) → (t1, L1), the log intensity is taken as linear in time; each level `ref ± k·C` crossed
(k = 1 … floor(|L1 − ref| / C)) gives one event at the linearly interpolated time
`t0 + (level − L0) / (L1 − L0) · (t1 − t0)`, polarity +1 when brighter. `C` is per pixel and per
polarity, fixed for a seed (nominal 0.2 with Gaussian mismatch). Refractory period: a crossing less
than `refractory_ns` after the pixel's previous event is dropped (the reference still moves on,
so the change is lost, as in a real pixel that is held in reset). Background noise: Poisson per
pixel at `noise_rate_hz`, random polarity, label `LABEL_NOISE`, independent of the reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evproc.types import LABEL_NOISE


@dataclass
class EsimParams:
    contrast: float = 0.2
    """Nominal contrast threshold (log intensity)."""
    contrast_sigma: float = 0.03
    """Std of the per-pixel threshold mismatch (log intensity)."""
    contrast_min: float = 0.05
    refractory_ns: int = 100_000
    noise_rate_hz: float = 0.1
    """Background noise events per pixel per second."""


def contrast_thresholds(n_pixels: int, params: EsimParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel positive and negative thresholds (float32), fixed for the generator's seed."""
    cp = rng.normal(params.contrast, params.contrast_sigma, n_pixels)
    cn = rng.normal(params.contrast, params.contrast_sigma, n_pixels)
    lo = params.contrast_min
    return np.maximum(cp, lo).astype(np.float32), np.maximum(cn, lo).astype(np.float32)


class EventSimulator:
    """Stateful ESIM over flat (H*W) log-intensity renders of a `width`-wide image."""

    def __init__(self, width: int, height: int, params: EsimParams, rng: np.random.Generator,
                 c_pos: np.ndarray | None = None, c_neg: np.ndarray | None = None) -> None:
        self.width, self.height = width, height
        self.n = width * height
        self.params = params
        self.rng = rng
        if c_pos is None or c_neg is None:
            c_pos, c_neg = contrast_thresholds(self.n, params, rng)
        self.c_pos, self.c_neg = c_pos.astype(np.float32), c_neg.astype(np.float32)
        self.ref: np.ndarray | None = None
        self.last_L: np.ndarray | None = None
        self.last_t_ns = 0
        self.last_event_ns = np.full(self.n, np.iinfo(np.int64).min // 2, np.int64)

    def reset(self, log_I: np.ndarray, t_ns: int) -> None:
        """Start from a render: references = current log intensity, no events."""
        self.ref = log_I.astype(np.float32).copy()
        self.last_L = self.ref.copy()
        self.last_t_ns = int(t_ns)

    def step(self, log_I: np.ndarray, t_ns: int, label_prev: np.ndarray | None = None,
             label_now: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Events in (last render time, `t_ns`], sorted by time: (t_ns, x, y, p, label).

        Label of an event: the object seen at its pixel at the later render, or at the earlier
        one when the later shows the static scene (an object that just left the pixel).
        """
        if self.ref is None or self.last_L is None:
            raise ValueError("EventSimulator.step before reset")
        t0, t1 = self.last_t_ns, int(t_ns)
        if t1 <= t0:
            raise ValueError("render times must increase")
        L0, L1 = self.last_L, log_I.astype(np.float32, copy=False)
        dL = L1 - self.ref
        pos = dL > 0
        C = np.where(pos, self.c_pos, self.c_neg)
        n_cross = np.floor(np.abs(dL) / C).astype(np.int32)
        idx = np.flatnonzero(n_cross)
        ts, ps, pix = [], [], []
        if idx.size:
            n_i = n_cross.take(idx)
            sgn = np.where(pos.take(idx), np.float32(1), np.float32(-1))
            C_i = C.take(idx)
            ref_i = self.ref.take(idx)
            L0_i = L0.take(idx)
            slope = L1.take(idx) - L0_i
            slope = np.where(slope == 0, np.float32(1e-12), slope)
            dt = float(t1 - t0)
            refr = self.params.refractory_ns
            last = self.last_event_ns
            sel = np.arange(idx.size)
            for k in range(1, int(n_i.max()) + 1):
                if k > 1:
                    sel = sel[n_i.take(sel) >= k]
                level = ref_i.take(sel) + sgn.take(sel) * (np.float32(k) * C_i.take(sel))
                frac = np.clip((level - L0_i.take(sel)) / slope.take(sel), 0.0, 1.0)
                t_k = t0 + np.maximum(np.rint(frac.astype(np.float64) * dt).astype(np.int64), 1)
                p_k = idx.take(sel)
                keep = t_k - last.take(p_k) >= refr
                if not np.all(keep):
                    t_k, p_k, s_k = t_k[keep], p_k[keep], sel[keep]
                else:
                    s_k = sel
                last[p_k] = t_k
                ts.append(t_k)
                pix.append(p_k)
                ps.append(sgn.take(s_k).astype(np.int8))
            self.ref[idx] = ref_i + sgn * n_i.astype(np.float32) * C_i
        # background noise
        lam = self.params.noise_rate_hz * self.n * (t1 - t0) * 1e-9
        n_noise = int(self.rng.poisson(lam)) if lam > 0 else 0
        if ts:
            t_all = np.concatenate(ts)
            pix_all = np.concatenate(pix)
            p_all = np.concatenate(ps)
            if label_now is not None:
                lab = label_now.take(pix_all)
                if label_prev is not None:
                    lab = np.where(lab == 0, label_prev.take(pix_all), lab)
            else:
                lab = np.zeros(t_all.size, np.uint16)
        else:
            t_all = np.empty(0, np.int64)
            pix_all = np.empty(0, np.int64)
            p_all = np.empty(0, np.int8)
            lab = np.empty(0, np.uint16)
        if n_noise:
            t_n = t0 + 1 + self.rng.integers(0, t1 - t0, n_noise)
            pix_n = self.rng.integers(0, self.n, n_noise)
            p_n = np.where(self.rng.random(n_noise) < 0.5, 1, -1).astype(np.int8)
            t_all = np.concatenate([t_all, t_n])
            pix_all = np.concatenate([pix_all, pix_n])
            p_all = np.concatenate([p_all, p_n])
            lab = np.concatenate([lab.astype(np.uint16), np.full(n_noise, LABEL_NOISE, np.uint16)])
        order = np.argsort(t_all, kind="stable")
        self.last_L = L1.copy()
        self.last_t_ns = t1
        pix_all = pix_all.take(order)
        return (t_all.take(order), (pix_all % self.width).astype(np.uint16), (pix_all // self.width).astype(np.uint16),
                p_all.take(order), lab.astype(np.uint16).take(order))
