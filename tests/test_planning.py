"""Planner (SPEC §6): force formulas, side memory, kernels, replay, kinematic UAV, scenarios."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from evproc.config import PlanningConfig
from evproc.errors import UsageError
from evproc.planning import (
    Planner,
    TrackTable,
    _kernel_params,
    attraction,
    box_nearest_point,
    closest_approach,
    forces_np,
    forces_py,
    make_scenario,
    obstacles_from_arrays,
    repulsion_magnitude,
    replay,
    rotational_magnitude,
    run_scenario,
    summarize,
    summary_markdown,
    uav_step,
)

CFG = PlanningConfig()
APF = CFG.apf
PARAMS = _kernel_params(APF)
GOAL = (0.0, 20.0, 1.0)
P0 = (0.0, 0.0, 1.0)


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# -- formulas -------------------------------------------------------------------------------


def test_closest_approach_known_answer():
    # obstacle 10 m ahead, 1 m to the side, closing at 5 m/s: t* = 2 s, miss 1 m
    t, miss = closest_approach(np.array([1.0, 10.0, 0.0]), np.array([0.0, -5.0, 0.0]), horizon_s=5.0)
    assert t == pytest.approx(2.0) and miss == pytest.approx(1.0)
    t, miss = closest_approach(np.array([1.0, 10.0, 0.0]), np.array([0.0, -5.0, 0.0]), horizon_s=1.0)
    assert t == pytest.approx(1.0) and miss == pytest.approx(math.hypot(1.0, 5.0))
    t, miss = closest_approach(np.array([0.0, 3.0, 0.0]), np.array([0.0, 1.0, 0.0]), horizon_s=5.0)
    assert t == 0.0 and miss == pytest.approx(3.0)  # receding: now is the closest


def test_attraction_saturates():
    assert np.allclose(attraction(P0, (0.0, 2.0, 1.0), 1.0, 3.0), [0.0, 2.0, 0.0])
    assert np.allclose(attraction(P0, GOAL, 1.5, 3.0), [0.0, 4.5, 0.0])


def test_repulsion_and_rotation_magnitudes():
    assert repulsion_magnitude(1.0, 2.0, 5.0, 0.05) == pytest.approx(2.0 * (1 - 0.2))
    assert repulsion_magnitude(2.0, 2.0, 5.0, 0.05) == pytest.approx(2.0 * (0.5 - 0.2) / 4)
    assert rotational_magnitude(2.0, 3.0, 5.0, 0.05) == pytest.approx(3.0 * (0.5 - 0.2) / 2)
    assert repulsion_magnitude(5.0, 2.0, 5.0, 0.05) == 0.0 and rotational_magnitude(5.1, 2.0, 5.0, 0.05) == 0.0
    assert repulsion_magnitude(-1.0, 1.0, 5.0, 0.05) == pytest.approx((20 - 0.2) / 0.0025)  # clipped at d_min


def test_box_nearest_point():
    lo, hi = np.array([-1.0, 9.0, 0.0]), np.array([1.0, 10.0, 2.0])
    assert np.allclose(box_nearest_point([0.3, 0.0, 1.0], lo, hi), [0.3, 9.0, 1.0])
    assert np.allclose(box_nearest_point([3.0, 12.0, 5.0], lo, hi), [1.0, 10.0, 2.0])


# -- forces -----------------------------------------------------------------------------------


def test_rotational_force_perpendicular_to_repulsion_with_known_values():
    obs = [(1, 0.4, 2.0, 1.0, 0.0, 0.0, 0.0, 0.3)]  # static, ahead and slightly right
    f = forces_py(P0, (0.0, 0.0, 0.0), GOAL, obs, {}, PARAMS)
    rep, rot = np.array(f.f_rep), np.array(f.f_rot)
    n = _unit(np.array(P0) - [0.4, 2.0, 1.0])
    d = math.hypot(0.4, 2.0) - 0.3 - APF.r_uav_m
    assert np.allclose(rep, repulsion_magnitude(d, APF.k_rep_m4_s, APF.d0_m, APF.d_min_m) * n)
    assert np.linalg.norm(rot) == pytest.approx(rotational_magnitude(d, APF.k_rot_m3_s, APF.d0_m, APF.d_min_m))
    assert abs(float(_unit(rot) @ _unit(rep))) < 1e-9
    assert rot[0] < 0 and rot[1] > 0  # around the obstacle on the free (left) side, toward the goal
    assert f.clearance_m == pytest.approx(d)
    assert np.allclose(f.f_att, [0.0, 3.0, 0.0])


def test_forces_vanish_beyond_influence_distance():
    r = 0.3
    for dist, inside in ((APF.d0_m + r + APF.r_uav_m + 0.01, False), (APF.d0_m + r + APF.r_uav_m - 0.05, True)):
        obs = [(1, dist * 0.6, dist * 0.8, 1.0, 0.0, 0.0, 0.0, r)]
        f = forces_py(P0, (0.0, 0.0, 0.0), GOAL, obs, {}, PARAMS)
        assert (np.linalg.norm(f.f_rep) > 0) == inside
        assert (np.linalg.norm(f.f_rot) > 0) == inside
        assert f.n_active == int(inside)


def test_classical_apf_has_no_rotation():
    obs = [(1, 0.4, 2.0, 1.0, 0.0, 0.0, 0.0, 0.3)]
    f = forces_py(P0, (0.0, 0.0, 0.0), GOAL, obs, {}, PARAMS, k_rot=0.0)
    assert f.f_rot == (0.0, 0.0, 0.0) and np.linalg.norm(f.f_rep) > 0


def test_head_on_uses_fixed_axis_left_and_other_obstacles_break_the_tie():
    ball = (1, 0.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.2)  # exactly on the line: ĝ ∥ n
    f = forces_py(P0, (0.0, 0.0, 0.0), GOAL, [ball], {}, PARAMS)
    assert np.allclose(f.tangents[1], (-1.0, 0.0, 0.0))  # left of +y heading is −x
    right = _kernel_params(dataclasses.replace(APF, rot_side="right"))
    assert np.allclose(forces_py(P0, (0, 0, 0), GOAL, [ball], {}, right).tangents[1], (1.0, 0.0, 0.0))
    wall_left = (2, -1.6, 0.5, 1.0, 0.0, 0.0, 0.0, 0.5)  # something on the left: escape right
    f = forces_py(P0, (0.0, 0.0, 0.0), GOAL, [ball, wall_left], {}, PARAMS)
    assert f.tangents[1][0] > 0.9


def test_dynamic_obstacle_enters_at_predicted_position():
    # ball 12 m ahead at −10 m/s, UAV at +2 m/s: meets after 1 s, 2 m ahead
    ball = (1, 0.5, 12.0, 1.0, 0.0, -10.0, 0.0, 0.2)
    f = forces_py(P0, (0.0, 2.0, 0.0), GOAL, [ball], {}, PARAMS)
    o = np.array([0.5, 2.0, 1.0])
    d = np.linalg.norm(np.array(P0) - o) - 0.2 - APF.r_uav_m
    assert np.allclose(f.f_rep, repulsion_magnitude(d, APF.k_rep_m4_s, APF.d0_m, APF.d_min_m) * _unit(np.array(P0) - o))
    assert f.collision  # miss 0.5 < 0.2 + 0.25 + 0.2
    assert f.clearance_m == pytest.approx(np.linalg.norm([0.5, 12.0, 0.0]) - 0.45)
    slow = (1, 0.5, 12.0, 1.0, 0.0, -0.3, 0.0, 0.2)  # below static_speed: observed position
    assert forces_py(P0, (0.0, 2.0, 0.0), GOAL, [slow], {}, PARAMS).n_active == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numpy_kernel_matches_plain_float_kernel(seed):
    rng = np.random.default_rng(seed)
    n = 12
    c = rng.normal(0, 2.5, size=(n, 3)) + [0.0, 3.0, 1.0]
    c[0] = [0.0, 3.0, 1.0]  # a head-on one
    v = rng.normal(0, 4.0, size=(n, 3)) * (rng.random((n, 1)) < 0.5)
    obs = obstacles_from_arrays(np.arange(n), c, v, rng.uniform(0.1, 0.5, n))
    memory = {int(i): tuple(_unit(rng.normal(size=3))) for i in range(0, n, 3)}
    for p in (P0, (0.3, 1.0, 1.2)):
        a = forces_py(p, (0.0, 2.0, 0.0), GOAL, obs, memory, PARAMS)
        b = forces_np(p, (0.0, 2.0, 0.0), GOAL, obs, memory, PARAMS)
        for x, y in ((a.f_att, b.f_att), (a.f_rep, b.f_rep), (a.f_rot, b.f_rot)):
            assert np.allclose(x, y, rtol=1e-9, atol=1e-9)
        assert (a.clearance_m, a.collision, a.n_active) == pytest.approx((b.clearance_m, b.collision, b.n_active))
        assert a.tangents.keys() == b.tangents.keys()
        for k in a.tangents:
            assert np.allclose(a.tangents[k], b.tangents[k])


def test_rotational_side_does_not_flip_between_steps_under_noise():
    """Head-on approach to an obstacle jittering ±5 cm across the line: the side is kept."""
    rng = np.random.default_rng(3)
    pl = Planner("apf-rot", APF)
    sides, naive = [], []
    for k in range(150):
        y = 0.02 * k
        p = (0.0, y, 1.0)
        jitter = rng.normal(0, 0.05, size=3)
        obs = [(7, jitter[0], 4.0 + jitter[1], 1.0 + jitter[2], 0.0, 0.0, 0.0, 0.3)]
        pl.step(k * 0.01, p, (0.0, 1.0, 0.0), GOAL, obs)
        sides.append(np.sign(pl.memory[7][0]))
        n = _unit(np.array(p) - obs[0][1:4])
        g = _unit(np.array(GOAL) - p)
        naive.append(np.sign((g - (g @ n) * n)[0]))  # the bare goal-side tangent
    assert len(set(sides)) == 1
    assert sum(a != b for a, b in zip(naive, naive[1:])) > 10  # the bare formula chatters


def test_memory_is_dropped_beyond_influence_distance():
    pl = Planner("apf-rot", APF)
    pl.step(0.0, P0, (0, 0, 0), GOAL, [(1, 0.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.2)])
    assert 1 in pl.memory
    pl.step(0.01, P0, (0, 0, 0), GOAL, [(1, 0.0, 9.0, 1.0, 0.0, 0.0, 0.0, 0.2)])
    assert pl.memory == {}


def test_command_saturated_and_yaw_along_motion():
    pl = Planner("apf", APF)
    st = pl.step(0.0, P0, (0.0, 0.0, 0.0), (20.0, 20.0, 1.0), [])
    assert np.linalg.norm(st.v_cmd) == pytest.approx(APF.v_max_m_s)
    assert st.yaw_cmd_rad == pytest.approx(math.pi / 4)
    st = pl.step(0.01, (20.0, 20.0, 1.0), (0.0, 0.0, 0.0), (20.0, 20.0, 1.0), [])
    assert st.yaw_cmd_rad == pytest.approx(math.pi / 4)  # held when the command is ~0


def test_roll_escapes_to_the_fixed_side_and_holds():
    pl = Planner("roll", APF)
    ball = [(1, 0.0, 10.0, 1.0, 0.0, -10.0, 0.0, 0.2)]
    st = pl.step(0.0, P0, (0.0, 3.0, 0.0), GOAL, ball)
    assert st.collision and np.allclose(st.f_rep, (-APF.roll_speed_m_s, 0.0, 0.0)) and st.f_rot == (0, 0, 0)
    st = pl.step(0.3, P0, (0.0, 3.0, 0.0), GOAL, [])  # gone, but still within roll_hold_s
    assert st.f_rep[0] < 0
    st = pl.step(0.3 + APF.roll_hold_s + 0.01, P0, (0.0, 3.0, 0.0), GOAL, [])
    assert st.f_rep == (0.0, 0.0, 0.0)


def test_bad_planner_and_config_raise():
    with pytest.raises(UsageError):
        Planner("dwa", APF)
    with pytest.raises(UsageError):
        Planner("apf-rot", dataclasses.replace(APF, rot_side="up"))
    with pytest.raises(UsageError):
        make_scenario("maze", 0, CFG)


# -- kinematic UAV and closed loop ------------------------------------------------------------


def test_uav_step_limits():
    v, a = uav_step(np.zeros(3), np.array([0.0, 3.0, 0.0]), 0.01, 0.15, 2.0, 3.0)
    assert np.allclose(a, [0.0, 2.0, 0.0]) and np.allclose(v, [0.0, 0.02, 0.0])  # clipped at a_max
    v, a = uav_step(np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.1, 0.0]), 0.01, 0.1, 2.0, 3.0)
    assert np.allclose(a, [0.0, 1.0, 0.0])  # (v_cmd − v)/τ
    v, _ = uav_step(np.array([0.0, 2.99, 0.0]), np.array([0.0, 10.0, 0.0]), 0.01, 0.15, 2.0, 3.0)
    assert np.linalg.norm(v) == pytest.approx(3.0)


def test_scenarios_are_seeded():
    a, b, c = make_scenario("random", 5, CFG), make_scenario("random", 5, CFG), make_scenario("random", 6, CFG)
    assert a == b and a != c
    r1 = run_scenario(make_scenario("head-on", 4, CFG), "apf-rot", CFG)
    r2 = run_scenario(make_scenario("head-on", 4, CFG), "apf-rot", CFG)
    assert np.array_equal(r1.p_m, r2.p_m)


@pytest.mark.parametrize("seed", [0, 1])
def test_local_minimum_apf_stalls_apf_rot_reaches_goal(seed):
    sc = make_scenario("local-minimum", seed, CFG)
    stuck = run_scenario(sc, "apf", CFG)
    assert not stuck.success and not stuck.collision
    assert np.linalg.norm(stuck.p_m[-1] - np.array(sc.goal_m)) > 8.0  # in front of the box
    assert abs(stuck.p_m[-1][0]) < 0.2
    free = run_scenario(sc, "apf-rot", CFG)
    assert free.success and free.time_to_goal_s < CFG.scenario.time_limit_s
    assert free.min_clearance_m > 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_head_on_ball_avoided_by_apf_rot_not_by_apf(seed):
    sc = make_scenario("head-on", seed, CFG)
    res = run_scenario(sc, "apf-rot", CFG)
    assert res.success and not res.collision and res.min_clearance_m > 0.1
    assert res.path_length_m > 19.0 and res.max_jerk_m_s3 > 0
    assert run_scenario(sc, "apf", CFG).collision  # braking alone does not escape a 10 m/s ball


def test_corridor_roll_hits_the_shelf():
    sc = make_scenario("corridor", 0, CFG)
    roll = run_scenario(sc, "roll", CFG)
    assert roll.collision
    shelf_hi_x = sc.boxes[0][2][0]
    assert roll.p_m[-1][0] < shelf_hi_x + CFG.apf.r_uav_m + 0.05  # at the left shelf, not the ball


def test_two_balls_second_ball_is_occluded_first():
    sc = make_scenario("two-balls", 0, CFG)
    res = run_scenario(sc, "apf-rot", CFG)
    assert res.success and set(res.balls) == {1, 2}
    (b1, v1, t1, _), (b2, v2, t2, _) = res.balls[1], res.balls[2]
    assert t1 == t2 and np.allclose(v1, v2)
    assert np.linalg.norm(np.cross(b2 - b1, v1)) < 1e-9  # same line, behind


def test_summary_counts():
    rows = [
        {"planner": "apf", "scenario": "x", "seed": 0, "success": True, "collision": False,
         "min_clearance_m": 0.5, "path_length_m": 1.0, "max_jerk": 1.0, "time_to_goal_s": 8.0},
        {"planner": "apf", "scenario": "x", "seed": 1, "success": False, "collision": True,
         "min_clearance_m": -0.1, "path_length_m": 1.0, "max_jerk": 1.0, "time_to_goal_s": math.nan},
    ]
    (s,) = summarize(rows)
    assert (s["runs"], s["success_rate"], s["collisions"], s["min_clearance_m"]) == (2, 0.5, 1, -0.1)
    assert s["median_time_to_goal_s"] == 8.0
    assert "| x | apf | 2 | 50 % | 1 | -0.10 |" in summary_markdown([s])


# -- open-loop replay -------------------------------------------------------------------------


def _poses(n=200, dt_ns=5_000_000):
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * dt_ns
    p = np.zeros((n, 3))
    p[:, 1] = 2.0 * (t - t[0]) * 1e-9
    p[:, 2] = 1.0
    v = np.tile([0.0, 2.0, 0.0], (n, 1))
    return t, p, v


def test_replay_matches_planner_and_ages_tracks():
    t, p, v = _poses()
    # one static track seen in the first 0.5 s only, at (0.3, 3, 1)
    tt = t[(t - t[0]) < 500_000_000][::2]
    tracks = TrackTable(tt, np.full(tt.shape, 5), np.tile([0.3, 3.0, 1.0], (tt.size, 1)), np.zeros((tt.size, 3)),
                        np.full(tt.shape, 0.25))
    cols = replay(t, p, v, np.full(t.size, math.pi / 2), tracks, (0.0, 6.0, 1.0), "apf-rot", CFG)
    assert np.all(np.diff(cols["t_ns"]) == 10_000_000)  # every replay_dt_s
    assert cols["t_ns"].size == 100
    k = 10  # 0.2 s: the track is fresh
    ref = Planner("apf-rot", APF)
    for i in range(k + 1):  # same history as the replay (side memory)
        ti = int(np.searchsorted(t, cols["t_ns"][i]))
        st = ref.step((cols["t_ns"][i] - t[0]) * 1e-9, tuple(p[ti]), tuple(v[ti]), (0.0, 6.0, 1.0),
                      [(5, 0.3, 3.0, 1.0, 0.0, 0.0, 0.0, 0.25)])
    assert np.allclose([cols["vx_cmd_m_s"][k], cols["vy_cmd_m_s"][k], cols["vz_cmd_m_s"][k]], st.v_cmd)
    assert np.allclose([cols["f_rot_x_m_s"][k], cols["f_rot_y_m_s"][k], cols["f_rot_z_m_s"][k]], st.f_rot)
    assert cols["clearance_m"][k] == pytest.approx(st.clearance_m)
    assert cols["n_obstacles"][k] == 1
    late = cols["t_ns"] - t[0] > 600_000_000  # > max age after the last row: no obstacle
    assert np.all(cols["n_obstacles"][late] == 0) and np.all(np.isnan(cols["clearance_m"][late]))
    assert np.allclose(cols["f_rep_y_m_s"][late], 0.0)


def test_replay_gives_a_command_per_window_whatever_the_odometry_rate():
    t, p, v = _poses(31, dt_ns=33_333_333)  # 30 Hz odometry over 1 s
    yaw = np.linspace(0.0, 0.3, t.size)
    cols = replay(t, p, v, yaw, TrackTable.empty(), (0.0, 30.0, 1.0), "apf", CFG)
    assert cols["t_ns"].size == 100 and np.all(np.diff(cols["t_ns"]) == 10_000_000)  # 10 ms windows
    np.testing.assert_allclose(cols["y_w_m"], 2.0 * (cols["t_ns"] - t[0]) * 1e-9, atol=1e-9)  # interpolated
    held = yaw[np.searchsorted(t, cols["t_ns"], side="right") - 1]
    np.testing.assert_allclose(cols["yaw_rad"], held)  # the latest recorded yaw


def test_replay_without_velocity_uses_finite_differences():
    t, p, _ = _poses(50)
    cols = replay(t, p, None, None, TrackTable.empty(), (0.0, 30.0, 1.0), "apf", CFG)
    assert np.allclose(cols["vy_w_m_s"], 2.0) and np.all(np.isnan(cols["yaw_rad"]))
    assert np.allclose(cols["vy_cmd_m_s"], APF.v_max_m_s)
    assert not cols["collision"].any()
    with pytest.raises(UsageError):
        replay(t[::-1], p, None, None, TrackTable.empty(), (0, 0, 0), "apf", CFG)


def test_an_obstacle_with_an_unknown_field_is_ignored_by_both_kernels():
    nan_ball = (1, math.nan, 3.0, 1.0, 0.0, 0.0, 0.0, 0.3)  # it pushed the UAV at full strength in +x
    ball = (2, 0.0, 4.0, 1.0, 0.0, -1.0, 0.0, 0.3)
    for kernel in (forces_py, forces_np):
        alone = kernel(P0, (0.0, 0.0, 0.0), GOAL, [nan_ball], {}, PARAMS)
        assert alone.f_rep == (0.0, 0.0, 0.0) and alone.n_active == 0 and alone.clearance_m == math.inf
        both = kernel(P0, (0.0, 0.0, 0.0), GOAL, [nan_ball, ball], {}, PARAMS)
        only = kernel(P0, (0.0, 0.0, 0.0), GOAL, [ball], {}, PARAMS)
        assert np.allclose(both.f_rep, only.f_rep) and both.n_active == 1


def test_head_on_along_the_rotation_axis_and_along_x_still_gives_a_unit_tangent():
    """The fixed axis parallel to the obstacle direction falls back to n × x̂, and to n × ŷ when
    that is along x too (it divided by zero)."""
    apf = dataclasses.replace(APF, rot_axis=(1.0, 0.0, 0.0))
    params = _kernel_params(apf)
    goal = (20.0, 0.0, 1.0)  # flying along +x, the ball head-on on the same line
    ball = (1, 4.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.3)
    tangents = []
    for kernel in (forces_py, forces_np):
        f = kernel(P0, (0.0, 0.0, 0.0), goal, [ball], {}, params)
        t = np.asarray(f.tangents[1])
        assert np.all(np.isfinite(f.f_rot)) and np.linalg.norm(t) == pytest.approx(1.0)
        assert abs(t[0]) < 1e-9  # perpendicular to the line of sight
        tangents.append(t)
    np.testing.assert_allclose(tangents[0], tangents[1], atol=1e-9)
