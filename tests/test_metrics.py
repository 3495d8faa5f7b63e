"""Ground-truth scoring (SPEC §5, ground-truth metrics) on hand-made windows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evproc.config import ScoringConfig
from evproc.detection import Detection
from evproc.metrics import GroundTruthScorer, event_confusion, match_detections, present_obstacles
from evproc.tracking import CollisionPrediction, Located, TrackState
from evproc.types import LABEL_NOISE, Obstacle

NOISE = LABEL_NOISE
MS = 1_000_000


def _det(cx, cy, w, h, label=1):
    return Detection(cx, cy, w, h, 0.0, int(w * h), label, (int(cx - w / 2), int(cy - h / 2),
                                                             int(w), int(h)))


def test_event_confusion_by_hand():
    dynamic = np.zeros((4, 6), bool)
    dynamic[1, 2] = dynamic[1, 3] = True
    x = np.array([2.0, 3.2, 2.0, 0.0, 5.0, 2.0, 9.0, 3.0])
    y = np.array([1.0, 0.9, 1.0, 0.0, 3.0, 1.0, 1.0, 1.0])
    lab = np.array([1, 1, 0, 1, 0, NOISE, 2, 2], dtype=np.uint16)
    # dynamic events: idx 0 (obst, TP), 1 (obst, TP), 2 (static, FP), 5 (noise, excluded), 7 (TP)
    # obstacle events off dynamic pixels: idx 3 (FN), idx 6 outside the image (FN)
    assert event_confusion(x, y, lab, dynamic) == (3, 1, 2)
    # nothing dynamic (the shortcut most windows take): every obstacle event is missed, noise excluded
    assert event_confusion(x, y, lab, np.zeros_like(dynamic)) == (0, 0, 5)


def test_present_obstacles_threshold():
    lab = np.array([3] * 20 + [4] * 19 + [0] * 50 + [NOISE] * 30, dtype=np.uint16)
    assert present_obstacles(lab, 20) == {3: 20}
    assert present_obstacles(lab, 19) == {3: 20, 4: 19}
    assert present_obstacles(lab[39:], 1) == {}  # static and noise only


def test_match_detections_majority():
    """SPEC §5: the obstacle owning >= 50 % of the events inside the rectangle, noise included;
    events whose labels message was lost (unknown) are left out."""
    from evproc.types import LABEL_MISSING

    groups = [  # (x of the rectangle, labels of the events in it)
        (10.0, [1] * 6 + [0] * 4),                    # 60 %: obstacle 1
        (30.0, [1] * 6 + [0] * 4 + [NOISE] * 5),      # 40 % once noise counts: none
        (50.0, [2] * 4 + [0] * 6),                    # 40 %: none
        (90.0, [NOISE] * 3),                          # noise is no obstacle
        (70.0, [5] * 2 + [0] * 2),                    # exactly 50 %: obstacle 5
        (110.0, [7] * 2 + [0] * 2 + [LABEL_MISSING] * 5),  # unknown left out: 50 %
    ]
    x = np.concatenate([np.full(len(lab), gx) for gx, lab in groups])
    y = np.full(x.size, 20.0)
    lab = np.concatenate([lab for _gx, lab in groups]).astype(np.uint16)
    dets = [_det(gx, 20, 4, 4) for gx, _lab in groups] + [_det(130, 20, 4, 4)]  # the last one empty
    assert match_detections(x, y, lab, dets, 0.5) == [1, None, None, None, 5, 7, None]
    assert match_detections(x, y, lab, dets, 0.6) == [1, None, None, None, None, None, None]
    assert match_detections(x, y, lab, [], 0.5) == []


def _track(tid, p, v, det_index, misses=0):
    return TrackState(tid, 0, np.asarray(p, float), np.asarray(v, float), 0.2, 3, misses,
                      det_index, np.eye(6))


def _window_events(n_ball, ball_xy, n_static=100, seed=0):
    rng = np.random.default_rng(seed)
    sx, sy = rng.uniform(0, 100, n_static), rng.uniform(60, 80, n_static)  # static rows 60–80
    bx = np.full(n_ball, float(ball_xy[0]))
    by = np.full(n_ball, float(ball_xy[1]))
    lab = np.concatenate([np.zeros(n_static), np.ones(n_ball)]).astype(np.uint16)
    return np.concatenate([sx, bx]), np.concatenate([sy, by]), lab


def test_scorer_end_to_end():
    cfg = ScoringConfig(presence_min_events=20, majority_fraction=0.5, range_m=12.0)
    sc = GroundTruthScorer(cfg)
    dyn = np.zeros((100, 120), bool)
    dyn[18:23, 28:33] = True
    cam = np.zeros(3)
    # obstacle 1 moves -y at 10 m/s from 20 m; camera static at the origin
    def obst(t_s):
        return [Obstacle(1, np.array([0.0, 20.0 - 10.0 * t_s, 0.0]), 0.2)]

    # w0 (t = 0.01 s, range 19.9 m): ball present (30 events), one detection on it + one FP
    x, y, lab = _window_events(30, (30, 20))
    dets = [_det(30, 20, 5, 5), _det(50, 70, 6, 6)]
    locs = [Located(19.0, 0.2, np.zeros(3), np.array([0.0, 19.8, 0.0])), None]
    sc.add_window(t_end_ns=10 * MS, duration_ns=10 * MS, x=x, y=y, labels=lab, dynamic=dyn,
                  detections=dets, obstacles=obst(0.01), p_world_cam=cam, located=locs)
    # w1 (t = 0.81 s, range 11.9 m): present, detected, confirmed track with a collision warning
    x, y, lab = _window_events(30, (30, 20), seed=1)
    dets = [_det(30, 20, 5, 5)]
    locs = [Located(11.0, 0.2, np.zeros(3), np.array([0.0, 11.8, 0.0]))]
    tracks = [_track(1, [0.0, 12.0, 0.0], [0.0, -9.0, 0.0], 0)]
    col = [CollisionPrediction(1.2, 0.1, True)]
    sc.add_window(t_end_ns=810 * MS, duration_ns=10 * MS, x=x, y=y, labels=lab, dynamic=dyn,
                  detections=dets, obstacles=obst(0.81), p_world_cam=cam, located=locs,
                  tracks=tracks, collisions=col)
    # w2 (t = 0.82 s, range 11.8 m): present, missed; the track coasts (error 0.3 m)
    x, y, lab = _window_events(30, (30, 20), seed=2)
    tracks = [_track(1, [0.0, 11.5, 0.0], [0.0, -9.5, 0.0], None, misses=1)]
    sc.add_window(t_end_ns=820 * MS, duration_ns=10 * MS, x=x, y=y, labels=lab,
                  dynamic=np.zeros_like(dyn), detections=[], obstacles=obst(0.82),
                  p_world_cam=cam, tracks=tracks, collisions=[CollisionPrediction(1.1, 0.1, True)])
    # w3 (t = 1.9 s, range 1.0 m: closest): only 10 events, not present; a static FP
    x, y, lab = _window_events(10, (30, 20), seed=3)
    sc.add_window(t_end_ns=1900 * MS, duration_ns=10 * MS, x=x, y=y, labels=lab, dynamic=dyn,
                  detections=[_det(50, 70, 6, 6)], obstacles=obst(1.9), p_world_cam=cam)

    r = sc.result()
    json.dumps(r)  # JSON-ready
    assert r["windows"] == 4 and r["duration_s"] == pytest.approx(0.04)
    o = r["object"]
    assert (o["detections"], o["matched"], o["present"], o["detected"]) == (4, 2, 3, 2)
    assert o["precision"] == pytest.approx(0.5) and o["recall"] == pytest.approx(2 / 3)
    assert o["false_per_s"] == pytest.approx(2 / 0.04)
    near = r["object_within_range"]  # windows w1, w2, w3 (range <= 12 m)
    assert near["windows"] == 3 and near["range_m"] == 12.0
    assert (near["detections"], near["matched"], near["present"], near["detected"]) == (2, 1, 2, 1)
    # track errors: w1 ‖(0, 12, 0) − (0, 11.9, 0)‖ = 0.1, w2 ‖11.5 − 11.8‖ = 0.3
    assert r["position_error_m"]["n"] == 2
    assert r["position_error_m"]["median"] == pytest.approx(0.2)
    assert r["position_error_m"]["p90"] == pytest.approx(0.28)
    # obstacle speed (finite differences) is 10 m/s: errors |9 − 10|, |9.5 − 10|
    assert r["speed_error_m_s"]["median"] == pytest.approx(0.75)
    # detection errors: 19.9 − 19.8 and 11.9 − 11.8
    assert r["detection_position_error_m"]["median"] == pytest.approx(0.1)
    ob = r["per_obstacle"]["1"]
    assert ob["closest_range_m"] == pytest.approx(1.0)
    assert r["first_detection_range_m"] == pytest.approx(11.9)
    assert ob["first_detection_time_before_closest_approach_s"] == pytest.approx(1.09)
    assert ob["collision_warning_time_before_closest_approach_s"] == pytest.approx(1.09)
    # event level: each window's 30 ball events at (30, 20) are on dynamic pixels except in w2
    e = r["event"]
    assert (e["tp"], e["fn"]) == (70, 30)
    assert e["recall"] == pytest.approx(0.7)


def test_scorer_empty_is_null_not_nan():
    r = GroundTruthScorer(ScoringConfig()).result()
    assert r["event"]["precision"] is None and r["object"]["recall"] is None
    assert r["position_error_m"]["median"] is None and r["first_detection_range_m"] is None
    json.dumps(r)


def test_speed_error_uses_the_ground_truth_velocity_when_given():
    """Irregular window ends (batch mode) and a perfect track: with the obstacle's own velocity
    the speed error is 0; differencing window ends would make it depend on their spacing."""
    from evproc.config import ScoringConfig
    from evproc.metrics import GroundTruthScorer

    v = np.array([10.0, 0.0, 0.0])
    sc = GroundTruthScorer(ScoringConfig())
    x, y = np.full(30, 50.0), np.full(30, 50.0)
    lab = np.ones(30, np.uint16)
    t_prev = 0
    for t in np.cumsum(np.random.default_rng(1).integers(2_000_000, 9_000_000, 40)):
        c = np.array([0.0, 5.0, 0.0]) + v * t * 1e-9
        sc.add_window(t_end_ns=int(t), duration_ns=int(t - t_prev), x=x, y=y, labels=lab,
                      dynamic=np.zeros((100, 100), bool), detections=[_det(50, 50, 10, 10)],
                      obstacles=[Obstacle(1, c, 0.2, v.copy())], p_world_cam=np.zeros(3), located=[None],
                      tracks=[_track(1, c, v, 0)], tracker_inputs=[0])
        t_prev = t
    r = sc.result()
    assert r["speed_error_m_s"]["median"] == pytest.approx(0.0, abs=1e-9)
    assert r["position_error_m"]["median"] == pytest.approx(0.0, abs=1e-9)


def test_events_of_unknown_label_are_not_scored():
    from evproc.types import LABEL_MISSING

    dyn = np.zeros((10, 10), bool)
    dyn[2, 2] = True
    x = np.array([2.0, 2.0, 2.0, 5.0, 5.0])
    y = np.array([2.0, 2.0, 2.0, 5.0, 5.0])
    lab = np.array([1, LABEL_MISSING, NOISE, 1, LABEL_MISSING], np.uint16)
    assert event_confusion(x, y, lab, dyn) == (1, 0, 1)  # the unknown and noise events count nowhere
    assert present_obstacles(np.array([LABEL_MISSING] * 30 + [4] * 20, np.uint16), 20) == {4: 20}


def test_detections_on_events_whose_labels_were_lost_are_not_scored():
    """A lost labels message (unknown labels): a window with every label unknown is not scored at
    object level, and in a partly lost one a detection whose events all lost theirs is left out
    (both counted as false positives before). A rectangle without any event stays false."""
    from evproc.types import LABEL_MISSING

    sc = GroundTruthScorer(ScoringConfig())
    dyn = np.zeros((100, 100), bool)
    ball = [Obstacle(1, np.array([0.0, 5.0, 0.0]), 0.2)]
    x, y = np.full(40, 50.0), np.full(40, 50.0)
    known = np.ones(40, np.uint16)
    lost = np.full(40, LABEL_MISSING, np.uint16)
    on_ball = _det(50, 50, 10, 10)
    args = dict(duration_ns=10 * MS, dynamic=dyn, obstacles=ball, p_world_cam=np.zeros(3))
    sc.add_window(t_end_ns=10 * MS, x=x, y=y, labels=known, detections=[on_ball], **args)
    sc.add_window(t_end_ns=20 * MS, x=x, y=y, labels=lost, detections=[on_ball], **args)
    # partly lost: 40 known ball events at (50, 50), 10 unknown at (20, 20); a detection on each,
    # and one on no event at all
    x3, y3 = np.r_[x, np.full(10, 20.0)], np.r_[y, np.full(10, 20.0)]
    lab3 = np.r_[known, np.full(10, LABEL_MISSING, np.uint16)]
    sc.add_window(t_end_ns=30 * MS, x=x3, y=y3, labels=lab3,
                  detections=[on_ball, _det(20, 20, 4, 4), _det(80, 80, 4, 4)], **args)
    o = sc.result()["object"]
    assert o["windows"] == 2 and (o["detections"], o["matched"]) == (3, 2)
    assert o["precision"] == pytest.approx(2 / 3) and o["false_per_s"] == pytest.approx(1 / 0.02)


def test_event_f1_is_zero_when_precision_and_recall_are():
    """F1 = 2TP / (2TP + FP + FN): 0, not undefined, with predictions and obstacle events but no hit."""
    sc = GroundTruthScorer(ScoringConfig())
    dyn = np.zeros((10, 10), bool)
    dyn[2, 2] = True
    sc.add_window(t_end_ns=10 * MS, duration_ns=10 * MS, x=np.array([2.0, 7.0]), y=np.array([2.0, 7.0]),
                  labels=np.array([0, 1], np.uint16), dynamic=dyn, detections=[], obstacles=[])
    e = sc.result()["event"]
    assert (e["precision"], e["recall"], e["f1"]) == (0.0, 0.0, 0.0)
    assert GroundTruthScorer(ScoringConfig()).result()["event"]["f1"] is None  # nothing at all


def test_first_detection_and_warning_count_from_the_tracks_confirmation():
    """A track confirmed (and warning) in w0 whose detection there matched nothing (the ball's
    events only 43 % of its rectangle), matched in w1: the ball was first detected and warned of in
    w0, at its range then (before, both came from w1)."""
    sc = GroundTruthScorer(ScoringConfig())
    det = _det(50, 50, 10, 10)
    ranges = []
    for k, (n_ball, n_static) in enumerate([(30, 40), (30, 10), (30, 10)]):
        t = (k + 1) * 10 * MS
        c = np.array([0.0, 15.0 - 0.13 * k, 0.0])
        ranges.append(float(np.linalg.norm(c)))
        x = np.full(n_ball + n_static, 50.0)
        lab = np.r_[np.ones(n_ball), np.zeros(n_static)].astype(np.uint16)
        sc.add_window(t_end_ns=t, duration_ns=10 * MS, x=x, y=x.copy(), labels=lab,
                      dynamic=np.zeros((100, 100), bool), detections=[det], obstacles=[Obstacle(1, c, 0.2)],
                      p_world_cam=np.zeros(3), located=[Located(15.0, 0.2, np.zeros(3), c)],
                      tracks=[_track(1, c, [0.0, -13.0, 0.0], 0)], tracker_inputs=[0],
                      collisions=[CollisionPrediction(1.0, 0.1, k == 0)])
    r = sc.result()
    ob = r["per_obstacle"]["1"]  # closest approach: w2 (0.03 s)
    assert r["first_detection_range_m"] == pytest.approx(ranges[0])
    assert ob["first_detection_time_before_closest_approach_s"] == pytest.approx(0.02)
    assert ob["collision_warning_time_before_closest_approach_s"] == pytest.approx(0.02)


def test_a_track_that_followed_clutter_first_counts_from_when_it_followed_the_obstacle():
    """A track confirmed on static clutter 20 m from the ball for 10 windows, then on the ball:
    the ball's first detection is when the track came to it (it went back to the clutter's
    confirmation, review), and a flag raised on the clutter is no warning of the ball."""
    sc = GroundTruthScorer(ScoringConfig())
    det = _det(50, 50, 10, 10)
    for k in range(14):
        t = (k + 1) * 10 * MS
        ball = np.array([0.0, 20.0 - 0.1 * k, 0.0])
        on_ball = k >= 10
        tr_pos = ball if on_ball else np.array([20.0, 0.0, 0.0])
        n_ball = 40 if on_ball and k >= 11 else 0  # matched from window 11, one window after it came
        x = np.full(n_ball + 40, 50.0)
        lab = np.r_[np.ones(n_ball), np.zeros(40)].astype(np.uint16)
        sc.add_window(t_end_ns=t, duration_ns=10 * MS, x=x, y=x.copy(), labels=lab,
                      dynamic=np.zeros((100, 100), bool), detections=[det], obstacles=[Obstacle(1, ball, 0.2)],
                      p_world_cam=np.zeros(3), located=[Located(15.0, 0.2, np.zeros(3), tr_pos)],
                      tracks=[_track(1, tr_pos, [0.0, -10.0, 0.0], 0)], tracker_inputs=[0],
                      collisions=[CollisionPrediction(1.0, 0.1, k < 10)])  # flags on the clutter only
    ob = sc.result()["per_obstacle"]["1"]
    assert sc.result()["first_detection_range_m"] == pytest.approx(19.0)  # window 10, when it came
    assert ob["collision_warning_time_before_closest_approach_s"] is None


def test_a_flag_of_a_track_gone_from_its_obstacle_is_no_warning_of_it():
    """Track 1 matched the ball, then jumped to clutter 3 m off it and flagged there: that flag
    was credited to the ball (warning 1.70 s before the closest approach, for the 1.40 s of the
    ball's own track 2; review). A track credits first detection and warning only while within
    `backdate_within_m` of the obstacle."""
    sc = GroundTruthScorer(ScoringConfig())
    x, y, lab = np.full(30, 50.0), np.full(30, 50.0), np.ones(30, np.uint16)

    def win(t_ms, tracks, flags, on_ball):
        c = np.array([0.0, 20.0 - 10.0 * t_ms / 1000, 0.0])
        sc.add_window(t_end_ns=t_ms * MS, duration_ns=10 * MS, x=x, y=y, labels=lab,
                      dynamic=np.zeros((100, 100), bool), detections=[_det(50, 50, 10, 10)] if on_ball else [],
                      obstacles=[Obstacle(1, c, 0.2)], p_world_cam=np.zeros(3),
                      located=[Located(c[1], 0.2, np.zeros(3), c)] if on_ball else [],
                      tracks=tracks, tracker_inputs=[0] if on_ball else [],
                      collisions=[CollisionPrediction(1.0, 0.1, f) for f in flags])

    win(100, [_track(1, [0.0, 19.0, 0.0], [0.0, -10.0, 0.0], 0)], [False], True)
    win(200, [_track(1, [3.0, 18.0, 0.0], [0.0, -10.0, 0.0], None)], [True], False)  # on clutter
    win(500, [_track(2, [0.0, 15.0, 0.0], [0.0, -10.0, 0.0], 0)], [True], True)
    win(1900, [], [], False)  # the closest approach, 1 m
    ob = sc.result()["per_obstacle"]["1"]
    assert ob["collision_warning_time_before_closest_approach_s"] == pytest.approx(1.40)
    assert ob["first_detection_time_before_closest_approach_s"] == pytest.approx(1.80)


def test_precision_one_per_obstacle_counts_a_second_detection_of_it_as_false():
    """SPEC's precision counts every detection whose events are mostly the obstacle's; beside it,
    `precision_one_per_obstacle` counts one per obstacle and window (a second fragment of the same
    ball is then false): two detections on the ball and one on nothing give 2/3 and 1/3."""
    sc = GroundTruthScorer(ScoringConfig())
    x, y, lab = _window_events(30, (30, 20))
    dets = [_det(30, 20, 5, 5), _det(30, 20, 4, 4), _det(50, 70, 6, 6)]
    sc.add_window(t_end_ns=10 * MS, duration_ns=10 * MS, x=x, y=y, labels=lab,
                  dynamic=np.zeros((100, 120), bool), detections=dets,
                  obstacles=[Obstacle(1, np.array([0.0, 5.0, 0.0]), 0.2)], p_world_cam=np.zeros(3))
    r = sc.result()
    for key in ("object", "object_within_range"):
        assert r[key]["precision"] == pytest.approx(2 / 3)
        assert r[key]["precision_one_per_obstacle"] == pytest.approx(1 / 3)
