"""ESIM event model (SPEC §7): level crossings at interpolated times, refractory period, noise."""

from __future__ import annotations

import numpy as np
import pytest

from evproc.sim.esim import EsimParams, EventSimulator, contrast_thresholds
from evproc.types import LABEL_NOISE


def _sim(width: int = 4, height: int = 1, C: float = 0.2, refractory_ns: int = 0, noise: float = 0.0) -> EventSimulator:
    params = EsimParams(contrast=C, contrast_sigma=0.0, refractory_ns=refractory_ns, noise_rate_hz=noise)
    n = width * height
    return EventSimulator(width, height, params, np.random.default_rng(0), np.full(n, C, np.float32), np.full(n, C, np.float32))


def test_rise_by_three_thresholds_gives_three_events_at_interpolated_times() -> None:
    C = 0.2
    sim = _sim(C=C)
    L0 = np.zeros(4, np.float32)
    sim.reset(L0, 1_000_000)
    L1 = L0.copy()
    L1[2] = 3 * C + 0.05  # pixel 2 rises by 3.25 C
    t, x, y, p, lab = sim.step(L1, 2_000_000)
    assert len(t) == 3
    assert np.all(x == 2) and np.all(y == 0) and np.all(p == 1)
    expected = 1_000_000 + np.array([1, 2, 3]) * C / float(L1[2]) * 1_000_000
    np.testing.assert_allclose(t, expected, atol=2)  # ns rounding (float32 levels)
    assert np.all(lab == 0)


def test_fall_gives_negative_events_and_reference_moves_by_whole_thresholds() -> None:
    C = 0.2
    sim = _sim(C=C)
    sim.reset(np.zeros(4, np.float32), 0)
    L1 = np.zeros(4, np.float32)
    L1[0] = -2.5 * C
    t, x, _, p, _ = sim.step(L1, 1000)
    assert list(p) == [-1, -1] and list(x) == [0, 0]
    # back up to -0.3 C: only the level -1 C is crossed (reference is -2 C, not -2.5 C)
    L2 = L1.copy()
    L2[0] = -0.3 * C
    t2, _, _, p2, _ = sim.step(L2, 2000)
    assert list(p2) == [1]
    # crossing of level -1 C on the segment from -2.5 C to -0.3 C
    assert t2[0] == pytest.approx(1000 + (1.5 / 2.2) * 1000, abs=1)


def test_refractory_period_drops_close_crossings() -> None:
    C = 0.2
    sim = _sim(C=C, refractory_ns=400_000)
    sim.reset(np.zeros(4, np.float32), 0)
    L1 = np.zeros(4, np.float32)
    L1[1] = 3 * C + 0.05  # crossings at 0.308, 0.615, 0.923 ms
    t, _, _, p, _ = sim.step(L1, 1_000_000)
    assert len(t) == 2  # the second is 0.31 ms after the first: dropped
    np.testing.assert_allclose(t, [1e6 * C / L1[1], 3e6 * C / L1[1]], atol=2)
    # the next step: a crossing within 400 us of the last event is dropped too
    L2 = L1.copy()
    L2[1] = L1[1] + C  # crosses 4 C at ~1.05 ms
    t2, *_ = sim.step(L2, 1_200_000)
    assert len(t2) == 0
    L3 = L2.copy()
    L3[1] = L2[1] + C
    t3, *_ = sim.step(L3, 2_000_000)
    assert len(t3) == 1 and t3[0] - t[-1] >= 400_000


def test_labels_take_the_object_seen_before_or_after() -> None:
    sim = _sim()
    sim.reset(np.zeros(4, np.float32), 0)
    L1 = np.full(4, 0.5, np.float32)
    prev = np.array([0, 7, 0, 0], np.uint16)
    now = np.array([0, 0, 7, 0], np.uint16)
    t, x, _, _, lab = sim.step(L1, 1000, prev, now)
    by_x = {int(xx): int(ll) for xx, ll in zip(x, lab)}
    assert by_x == {0: 0, 1: 7, 2: 7, 3: 0}


def test_background_noise_rate_and_label() -> None:
    sim = _sim(width=100, height=100, noise=5.0)
    sim.reset(np.zeros(10_000, np.float32), 0)
    t, x, y, p, lab = sim.step(np.zeros(10_000, np.float32), 1_000_000_000)
    expected = 5.0 * 10_000
    assert abs(len(t) - expected) < 5 * np.sqrt(expected)
    assert np.all(lab == LABEL_NOISE)
    assert np.all(np.diff(t) >= 0)
    assert abs(np.mean(p == 1) - 0.5) < 0.02


def test_thresholds_are_seeded_per_pixel() -> None:
    params = EsimParams(contrast=0.2, contrast_sigma=0.03)
    a = contrast_thresholds(1000, params, np.random.default_rng(5))
    b = contrast_thresholds(1000, params, np.random.default_rng(5))
    np.testing.assert_array_equal(a[0], b[0])
    assert abs(a[0].mean() - 0.2) < 0.005 and abs(a[0].std() - 0.03) < 0.005
