"""Planner benchmark: one APF iteration (plain-float and numpy kernels) and the closed-loop targets.

Speed: `Planner.step` with N dynamic obstacles (N = 10 is the issue's target: < 50 µs), timed with
`time.perf_counter` over many iterations, best of 5 repeats. The numpy kernel is measured beside the
plain-float kernel in the same process, so the ratio holds on a noisy machine.
Closed loop: `apf-rot` collisions in `head-on` and `two-balls` (target: 0 of 100 seeds) and success in
`local-minimum` against `apf`.
"""

from __future__ import annotations

import time

import numpy as np

from evproc.bench import BenchRow
from evproc.config import PlanningConfig
from evproc.planning import Planner, make_scenario, obstacles_from_arrays, run_scenario

STAGE = "planning"


def random_obstacles(n: int, seed: int = 0) -> list:
    """`n` dynamic spheres within 1–5 m of the origin (all inside the influence distance)."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    centres = direction * rng.uniform(1.0, 5.0, size=(n, 1))
    velocities = rng.normal(0.0, 5.0, size=(n, 3))
    return obstacles_from_arrays(np.arange(n), centres, velocities, rng.uniform(0.1, 0.4, size=n))


def time_step_us(n: int, kernel: str, iterations: int, cfg: PlanningConfig | None = None) -> float:
    """Best-of-5 mean time of one `apf-rot` planner iteration with `n` obstacles (µs)."""
    cfg = cfg or PlanningConfig()
    obstacles = random_obstacles(n)
    planner = Planner("apf-rot", cfg.apf, kernel=kernel)
    p, v, goal = (0.0, 0.0, 1.0), (0.0, 3.0, 0.0), (0.0, 20.0, 1.0)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for i in range(iterations):
            planner.step(i * 0.01, p, v, goal, obstacles)
        best = min(best, (time.perf_counter() - t0) / iterations)
    return best * 1e6


def run(quick: bool) -> list[BenchRow]:
    """Benchmark rows; `quick` uses fewer iterations and 10 instead of 100 seeds."""
    iters = 2000 if quick else 20000
    rows: list[BenchRow] = []
    for n in (10, 100):
        t_py = time_step_us(n, "py", iters if n == 10 else iters // 10)
        t_np = time_step_us(n, "numpy", iters if n == 10 else iters // 10)
        rows.append(BenchRow(STAGE, f"apf-rot iteration, {n} obstacles, plain-float kernel", t_py, "µs",
                             reference="numpy kernel", ratio=t_np / t_py,
                             target="< 50 µs" if n == 10 else None,
                             paper="< 0.2 s per iteration" if n == 10 else None))
        rows.append(BenchRow(STAGE, f"apf-rot iteration, {n} obstacles, numpy kernel", t_np, "µs"))
    cfg = PlanningConfig()
    seeds = range(10 if quick else 100)
    for scen in ("head-on", "two-balls"):
        res = [run_scenario(make_scenario(scen, s, cfg), "apf-rot", cfg) for s in seeds]
        rows.append(BenchRow(STAGE, f"apf-rot collisions in {scen} ({len(res)} seeds, 20 ms latency, 5 cm noise)",
                             float(sum(r.collision for r in res)), "runs", target="0"))
    for planner in ("apf-rot", "apf"):
        res = [run_scenario(make_scenario("local-minimum", s, cfg), planner, cfg) for s in seeds]
        rows.append(BenchRow(STAGE, f"{planner} success in local-minimum ({len(res)} seeds)",
                             sum(r.success for r in res) / len(res), "fraction",
                             target="apf-rot 1, apf 0" if planner == "apf-rot" else None))
    return rows
