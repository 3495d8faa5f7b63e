"""Scoring detection and tracking against simulator ground truth (SPEC §5, ground-truth metrics).

Per window the caller gives the compensated event positions (undistorted px) with their labels
(obstacle id, 0 static scene, 65535 noise, 65534 unknown: the labels message was lost, never
scored), the detector's output, the ground-truth obstacles at the window end (W), the camera
position at the window end (W), and optionally the 3D detections, the confirmed tracks and their
collision predictions. `GroundTruthScorer.result()` gives `metrics.json`.

- event level: an event is positive when its label is an obstacle id, predicted positive when its
  pixel is dynamic (in a kept component); noise events are excluded.
- object level: a detection matches the obstacle owning ≥ `majority_fraction` of the events
  inside its rectangle (noise included, as SPEC §5 has it), else it is a false positive; an
  obstacle with ≥ `presence_min_events` events in the window is present; precision = matched /
  detections, recall = detected / present.
- 3D: each track is assigned the obstacle its detections matched most often; error = distance
  between the track's position and that obstacle's centre at the same time (the window end: the
  sync interpolates the ground truth there); speed error = |‖v_track‖ − ‖v_obstacle‖| with the
  obstacle's velocity from the ground truth around the window end (else from consecutive windows).
- first detection: the first confirmed window of a track assigned to the obstacle (assigned by
  the matches of its detections, which may come a few windows after its confirmation); range from
  the camera and time before the closest approach (minimum camera–obstacle distance over the
  windows scored); likewise the first collision warning of such a track.
- labels lost (unknown): a window whose every label is unknown is not scored at object level; in
  one partly lost, a detection whose events all have unknown labels is left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evproc.config import ScoringConfig
from evproc.detection import Detection, pixel_index
from evproc.geometry import norm
from evproc.tracking import CollisionPrediction, Located, TrackState
from evproc.types import LABEL_MISSING, LABEL_NOISE, LABEL_STATIC, Obstacle


def event_confusion(
    x: np.ndarray, y: np.ndarray, labels: np.ndarray, dynamic: np.ndarray
) -> tuple[int, int, int]:
    """(TP, FP, FN) of "event lies on a dynamic pixel" against labels, noise (and unknown) excluded.

    `x, y`: event positions (px, rounded to the nearest pixel; outside the image = not dynamic);
    `labels`: per event; `dynamic`: H×W bool.
    """
    h, w = dynamic.shape
    labels = np.asarray(labels)
    keep = (labels != LABEL_NOISE) & (labels != LABEL_MISSING)
    truth = (labels != LABEL_STATIC) & keep
    if not dynamic.any():  # most windows: nothing predicted dynamic
        return 0, 0, int(np.count_nonzero(truth))
    idx, inside = pixel_index(x, y, w, h)
    pred = np.zeros(labels.shape, dtype=bool)
    pred[inside] = dynamic.ravel()[idx[inside]]
    pred &= keep
    tp = int(np.count_nonzero(pred & truth))
    fp = int(np.count_nonzero(pred & ~truth))
    fn = int(np.count_nonzero(~pred & truth))
    return tp, fp, fn


def present_obstacles(labels: np.ndarray, min_events: int) -> dict[int, int]:
    """Obstacle id → event count, for the obstacles with at least `min_events` events."""
    labels = np.asarray(labels)
    obstacle = (labels != LABEL_NOISE) & (labels != LABEL_STATIC) & (labels != LABEL_MISSING)
    if not obstacle.any():
        return {}
    counts = np.bincount(labels[obstacle])  # obstacle ids are small integers (uint16 labels)
    return {int(i): int(counts[i]) for i in np.flatnonzero(counts >= max(min_events, 1))}


def unscored_detections(
    x: np.ndarray, y: np.ndarray, missing: np.ndarray, detections: Sequence[Detection]
) -> list[bool]:
    """For each detection, whether every event inside its rectangle has an unknown label (its
    labels message was lost; `missing`: per event): it cannot be scored (a rectangle without
    events still can: false)."""
    if not detections or not missing.any():
        return [False] * len(detections)
    xr = np.rint(np.asarray(x, dtype=np.float64))
    yr = np.rint(np.asarray(y, dtype=np.float64))
    out = []
    for det in detections:
        inside = det.contains(xr, yr)
        out.append(bool(inside.any()) and bool(missing[inside].all()))
    return out


def match_detections(
    x: np.ndarray,
    y: np.ndarray,
    labels: np.ndarray,
    detections: Sequence[Detection],
    majority_fraction: float,
) -> list[int | None]:
    """For each detection, the obstacle id owning ≥ `majority_fraction` of the events inside its
    rectangle, noise included (event positions rounded to the nearest pixel; events of unknown
    label left out), else None."""
    if not detections:
        return []
    labels = np.asarray(labels)
    keep = labels != LABEL_MISSING
    xr = np.rint(np.asarray(x, dtype=np.float64)[keep])
    yr = np.rint(np.asarray(y, dtype=np.float64)[keep])
    lab = labels[keep]
    out: list[int | None] = []
    for det in detections:
        inside = det.contains(xr, yr)
        n = int(np.count_nonzero(inside))
        if n == 0:
            out.append(None)
            continue
        inside_lab = lab[inside]
        ids, counts = np.unique(inside_lab[(inside_lab != LABEL_STATIC) & (inside_lab != LABEL_NOISE)],
                                return_counts=True)
        if ids.size == 0:
            out.append(None)
            continue
        k = int(np.argmax(counts))  # ties: the smallest id
        out.append(int(ids[k]) if counts[k] >= majority_fraction * n else None)
    return out


@dataclass
class _ObjectCounts:
    detections: int = 0
    matched: int = 0
    matched_once: int = 0
    present: int = 0
    detected: int = 0
    windows: int = 0
    duration_ns: int = 0

    def as_dict(self) -> dict[str, object]:
        dur_s = self.duration_ns * 1e-9
        return {
            "precision": _ratio(self.matched, self.detections),
            "precision_one_per_obstacle": _ratio(self.matched_once, self.detections),
            "recall": _ratio(self.detected, self.present),
            "false_per_s": _ratio(self.detections - self.matched, dur_s),
            "detections": self.detections,
            "matched": self.matched,
            "present": self.present,
            "detected": self.detected,
            "windows": self.windows,
        }


@dataclass
class _ObstacleHistory:
    closest_range_m: float = float("inf")
    closest_t_ns: int | None = None
    first_track_t_ns: int | None = None
    first_track_range_m: float | None = None
    first_warning_t_ns: int | None = None
    last_centre: np.ndarray | None = None
    last_t_ns: int | None = None
    velocity: np.ndarray | None = None


@dataclass(frozen=True)
class WindowScore:
    """One window's object-level outcome: obstacle id (or None) per detection, present ids."""

    matches: list[int | None]
    present: dict[int, int]
    tp: int
    fp: int
    fn: int


def _ratio(a: float, b: float) -> float | None:
    return float(a) / float(b) if b else None


def _stats(values: list[float], p90: bool = True) -> dict[str, object]:
    if not values:
        out: dict[str, object] = {"median": None, "n": 0}
        if p90:
            out["p90"] = None
        return out
    v = np.asarray(values, dtype=np.float64)
    out = {"median": float(np.median(v)), "n": int(v.size)}
    if p90:
        out["p90"] = float(np.percentile(v, 90))
    return out


class GroundTruthScorer:
    """Accumulates the ground-truth metrics window by window (memory grows with detections and
    tracks scored, not with events)."""

    def __init__(self, cfg: ScoringConfig) -> None:
        self.cfg = cfg
        self._tp = self._fp = self._fn = 0
        self._all = _ObjectCounts()
        self._near = _ObjectCounts()
        self._pos_err: list[float] = []
        self._speed_err: list[float] = []
        self._vel_err: list[float] = []
        self._det_err: list[float] = []
        self._votes: dict[int, dict[int, int]] = {}
        self._obstacles: dict[int, _ObstacleHistory] = {}
        self._following: dict[int, dict[int, list[Any]]] = {}
        """Track id → obstacle id → [start (window end, ns), the camera's range to the obstacle
        then (m), the first collision flag since (ns) or None] of the unbroken run of windows in
        which the track has stayed within `backdate_within_m` of the obstacle's centre."""

    def _track_obstacle(self, track_id: int) -> int | None:
        votes = self._votes.get(track_id)
        if not votes:
            return None
        return min(votes, key=lambda k: (-votes[k], k))

    def add_window(
        self,
        *,
        t_end_ns: int,
        duration_ns: int,
        x: np.ndarray,
        y: np.ndarray,
        labels: np.ndarray,
        dynamic: np.ndarray,
        detections: Sequence[Detection],
        obstacles: Sequence[Obstacle],
        p_world_cam: np.ndarray | None = None,
        located: Sequence[Located | None] | None = None,
        tracks: Sequence[TrackState] = (),
        tracker_inputs: Sequence[int] | None = None,
        collisions: Sequence[CollisionPrediction] | None = None,
    ) -> WindowScore:
        """Score one window.

        `x, y, labels`: compensated events of the window (px) and their labels; `dynamic`: H×W
        bool; `obstacles`: ground truth at `t_end_ns` (W); `p_world_cam`: camera position (W, m);
        `located`: 3D of each detection (None without depth); `tracks`: confirmed tracks after this
        window; `tracker_inputs[j]`: index in `detections` of the tracker's j-th input (default:
        the detections with a 3D location, in order); `collisions`: one per track.
        """
        cfg = self.cfg
        tp, fp, fn = event_confusion(x, y, labels, dynamic)
        self._tp += tp
        self._fp += fp
        self._fn += fn
        matches = match_detections(x, y, labels, detections, cfg.majority_fraction)
        present = present_obstacles(labels, cfg.presence_min_events) if tp + fn else {}  # no obstacle event: none
        detected = {m for m in matches if m is not None}
        n_matched = sum(m is not None for m in matches)
        # a window whose every label was lost is not scored at object level; in one partly lost,
        # the detections whose events all lost theirs are left out (they were false positives)
        scored_window, n_scored = True, len(detections)
        if detections or tp + fn == 0:  # (a window with obstacle events has known labels)
            missing = np.asarray(labels) == LABEL_MISSING
            if missing.any():
                scored_window = not bool(missing.all())
                n_scored = (len(detections) - sum(unscored_detections(x, y, missing, detections))
                            if scored_window else 0)

        centres = {o.id: np.asarray(o.centre_world_m, dtype=np.float64) for o in obstacles}
        ranges: dict[int, float] = {}
        if p_world_cam is not None:
            pc = np.asarray(p_world_cam, dtype=np.float64)
            ranges = {k: norm(c - pc) for k, c in centres.items()}

        groups = [self._all] if scored_window else []
        near_ids = {k for k, r in ranges.items() if r <= cfg.range_m}
        if near_ids and scored_window:
            groups.append(self._near)
        for g in groups:
            g.windows += 1
            g.duration_ns += int(duration_ns)
            g.detections += n_scored
            g.matched += n_matched
            g.matched_once += len(detected)
        self._all.present += len(present)
        self._all.detected += len(detected & set(present))
        if near_ids and scored_window:
            near_present = set(present) & near_ids
            self._near.present += len(near_present)
            self._near.detected += len(detected & near_present)

        given = {o.id: o.velocity_world_m_s for o in obstacles if o.velocity_world_m_s is not None}
        for k, c in centres.items():
            h = self._obstacles.setdefault(k, _ObstacleHistory())
            if k in given:
                h.velocity = np.asarray(given[k], dtype=np.float64)
            elif h.last_centre is not None and h.last_t_ns is not None and t_end_ns > h.last_t_ns:
                h.velocity = (c - h.last_centre) / ((t_end_ns - h.last_t_ns) * 1e-9)
            h.last_centre, h.last_t_ns = c, int(t_end_ns)
            if k in ranges and ranges[k] < h.closest_range_m:
                h.closest_range_m, h.closest_t_ns = ranges[k], int(t_end_ns)

        if located is not None:
            for m, loc in zip(matches, located, strict=True):
                if m is not None and loc is not None and m in centres:
                    self._det_err.append(norm(loc.p_world_m - centres[m]))

        if tracks:
            if tracker_inputs is None:
                tracker_inputs = ([i for i, loc in enumerate(located) if loc is not None]
                                  if located is not None else list(range(len(detections))))
            for n, tr in enumerate(tracks):
                # a track's first detection and warning of an obstacle go back over the windows it
                # has followed it before its first match (its first detections may match nothing)
                flagged = collisions is not None and collisions[n].collision
                runs = self._following.setdefault(tr.track_id, {})
                for k, c in centres.items():
                    if norm(tr.position_m - c) > cfg.backdate_within_m:
                        runs.pop(k, None)
                    elif k not in runs:
                        runs[k] = [int(t_end_ns), ranges.get(k), int(t_end_ns) if flagged else None]
                    elif flagged and runs[k][2] is None:
                        runs[k][2] = int(t_end_ns)
                if tr.detection_index is not None:
                    m = matches[tracker_inputs[tr.detection_index]]
                    if m is not None:
                        votes = self._votes.setdefault(tr.track_id, {})
                        votes[m] = votes.get(m, 0) + 1
                k = self._track_obstacle(tr.track_id)
                if k is None or k not in centres:
                    continue
                self._pos_err.append(norm(tr.position_m - centres[k]))
                h = self._obstacles[k]
                if h.velocity is not None:
                    self._speed_err.append(abs(norm(tr.velocity_m_s) - norm(h.velocity)))
                    self._vel_err.append(norm(tr.velocity_m_s - h.velocity))
                run = runs.get(k)
                if run is None:  # the track is over backdate_within_m from its obstacle now: its
                    continue  # flag there is of something else (it was credited to k: review)
                t_first, range_first, t_warned = run
                if h.first_track_t_ns is None or t_first < h.first_track_t_ns:
                    h.first_track_t_ns, h.first_track_range_m = t_first, range_first
                if t_warned is not None and (h.first_warning_t_ns is None or t_warned < h.first_warning_t_ns):
                    h.first_warning_t_ns = t_warned
        return WindowScore(matches, present, tp, fp, fn)

    def result(self) -> dict[str, object]:
        """`metrics.json` (SPEC §8): JSON-ready, None where a figure is undefined."""
        precision = _ratio(self._tp, self._tp + self._fp)
        recall = _ratio(self._tp, self._tp + self._fn)
        f1 = _ratio(2 * self._tp, 2 * self._tp + self._fp + self._fn)  # 0 when P = R = 0, as sklearn
        per_obstacle: dict[str, dict[str, object]] = {}
        for k in sorted(self._obstacles):
            h = self._obstacles[k]
            closest = h.closest_t_ns

            def before(t: int | None, closest: int | None = closest) -> float | None:
                return None if t is None or closest is None else (closest - t) * 1e-9

            per_obstacle[str(k)] = {
                "closest_range_m": h.closest_range_m if closest is not None else None,
                "first_detection_range_m": h.first_track_range_m,
                "first_detection_time_before_closest_approach_s": before(h.first_track_t_ns),
                "collision_warning_time_before_closest_approach_s": before(h.first_warning_t_ns),
            }
        first_ranges = [v["first_detection_range_m"] for v in per_obstacle.values()
                        if v["first_detection_range_m"] is not None]
        near = self._near.as_dict()
        near["range_m"] = self.cfg.range_m
        return {
            "event": {"precision": precision, "recall": recall, "f1": f1,
                      "tp": self._tp, "fp": self._fp, "fn": self._fn},
            "object": self._all.as_dict(),
            "object_within_range": near,
            "position_error_m": _stats(self._pos_err),
            "speed_error_m_s": _stats(self._speed_err, p90=False),
            "velocity_error_m_s": _stats(self._vel_err, p90=False),
            "detection_position_error_m": _stats(self._det_err),
            "first_detection_range_m": min(first_ranges) if first_ranges else None,
            "per_obstacle": per_obstacle,
            "windows": self._all.windows,
            "duration_s": self._all.duration_ns * 1e-9,
        }
