"""Trajectory library: outlier rejection, SE(3) smoothing, the target frame, the manipulation segment
and keyframes, on trajectories whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert, make_pose, rotation_distance
from spot_pipeline.synth.tasks import TASKS, plan_demo, task_objects
from spot_pipeline.trajectory.canonical import robust_target
from spot_pipeline.trajectory.filters import bridge, reject_outliers, savgol_se3, settle_carried, speeds
from spot_pipeline.trajectory.keyframes import KeyframeConfig, end_state, keyframes
from spot_pipeline.trajectory.segments import find_segments

FPS = 30.0
UP = np.array([0.0, 0.0, 1.0])  # the synthetic table frame's up


def _path(positions: np.ndarray, angles: np.ndarray | None = None) -> np.ndarray:
    """Poses (N, 4, 4) at positions (N, 3), turned about z by angles (N,)."""
    angles = np.zeros(len(positions)) if angles is None else angles
    return np.stack(
        [
            make_pose(Rotation.from_rotvec([0, 0, a]).as_matrix(), p)
            for p, a in zip(positions, angles, strict=True)
        ]
    )


def _noisy(X: np.ndarray, rng, metres: float = 0.0015, degrees: float = 0.5) -> np.ndarray:
    out = X.copy()
    out[:, :3, 3] += rng.normal(0, metres, (len(X), 3))
    out[:, :3, :3] = (
        out[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, np.radians(degrees), (len(X), 3))).as_matrix()
    )
    return out


def test_spikes_are_rejected_bridged_and_the_rest_smoothed():
    rng = np.random.default_rng(0)
    s = np.linspace(0, 1, 120)
    truth = _path(np.stack([0.3 * s, 0.1 * s**2, 0.02 * np.sin(3 * s)], 1), 1.5 * s)
    observed = _noisy(truth, rng)
    observed[40, :3, 3] += [0.08, 0, 0]  # a jump no hand makes
    observed[70, :3, :3] = observed[70, :3, :3] @ Rotation.from_rotvec([0, 0.9, 0]).as_matrix()
    confidence = np.ones(120)
    confidence[90:94] = 0.1  # lost for a moment
    good = reject_outliers(observed, confidence, np.ones(120, bool), 0.5, 0.03, np.radians(15))
    assert set(np.nonzero(~good)[0]) == {40, 70, 90, 91, 92, 93}
    smoothed = savgol_se3(bridge(observed, good), 9, 2)
    raw_mm = np.linalg.norm(observed[good, :3, 3] - truth[good, :3, 3], axis=1).mean() * 1000
    smooth_mm = np.linalg.norm(smoothed[:, :3, 3] - truth[:, :3, 3], axis=1) * 1000
    assert np.percentile(smooth_mm, 95) < 2.5 and smooth_mm.mean() < 0.6 * raw_mm, (smooth_mm, raw_mm)
    smooth_deg = np.degrees(rotation_distance(smoothed[:, :3, :3], truth[:, :3, :3]))
    assert smooth_deg.max() < 1.0
    # Smoothing leaves a smooth path where it is (a quadratic fit reproduces a quadratic exactly).
    quadratic = _path(np.stack([0.2 * s**2, 0 * s, 0 * s], 1), 0.4 * s)
    assert np.abs(savgol_se3(quadratic)[:, :3, 3] - quadratic[:, :3, 3]).max() < 1e-9


def test_a_still_target_is_averaged_and_a_moved_one_followed():
    rng = np.random.default_rng(1)
    positions = np.zeros((150, 3))
    positions[60:80, 0] = np.linspace(0, 0.2, 20)  # pushed 20 cm in 20 frames
    positions[80:] = [0.2, 0, 0]
    truth = _path(positions)
    used, moving = robust_target(_noisy(truth, rng), np.ones(150, bool), 0.015, np.radians(5), 15)
    error_mm = np.linalg.norm(used[:, :3, 3] - truth[:, :3, 3], axis=1) * 1000
    assert error_mm[:55].max() < 0.6 and error_mm[85:].max() < 0.6  # averaged: far below the 1.5 mm noise
    assert moving[62:78].all() and not moving[:55].any() and not moving[85:].any()


def test_a_still_target_whose_estimate_wavers_at_the_end_keeps_its_pose():
    """The last frames' estimate drifting 3 cm (the target leaving the view) is no move of the target."""
    rng = np.random.default_rng(3)
    positions = np.zeros((150, 3))
    positions[142:, 0] = np.linspace(0.005, 0.03, 8)
    used, moving = robust_target(_noisy(_path(positions), rng), np.ones(150, bool), 0.015, np.radians(5), 15)
    assert not moving.any() and np.linalg.norm(used[:, :3, 3], axis=1).max() < 0.002


def test_a_carried_run_keeps_the_turn_last_seen():
    """Frames 0–19 seen, 20–24 vanishing (the estimate tilting), 25–59 carried 10 cm in: the run and the
    vanishing frames hold the turn last seen, and keep their positions (where the hand let go is the
    tracker's to say: it takes the frames of the hand leaving back)."""
    x = np.r_[np.linspace(0, 0.05, 25), np.linspace(0.05, 0.15, 20), np.full(15, 0.15)]
    tilted = _path(np.stack([x, 0 * x, 0 * x], 1), np.r_[np.zeros(20), np.radians(np.linspace(2, 10, 40))])
    confidence = np.r_[np.full(20, 0.9), np.linspace(0.7, 0.5, 5), np.zeros(35)]
    carried = np.r_[np.zeros(25, bool), np.ones(35, bool)]
    out = settle_carried(tilted, carried, confidence, 0.8)
    assert np.allclose(out[:20], tilted[:20])
    assert np.degrees(rotation_distance(out[20:, :3, :3], np.eye(3)[None])).max() < 1e-6
    assert np.allclose(out[:, :3, 3], tilted[:, :3, 3])


def test_keyframes_follow_the_distance_and_stop_rules():
    # +x at 10 cm/s for 1 s, still for 1 s, back at 10 cm/s for 0.7 s, still; then a turn of 70° at 35°/s.
    velocity = np.r_[
        np.full(30, 0.1), np.zeros(30), np.full(21, -0.1), np.zeros(30), np.zeros(60), np.zeros(20)
    ]
    x = np.r_[0.0, np.cumsum(velocity) / FPS][:-1]
    turn = np.r_[np.zeros(111), np.radians(35.0) * np.arange(1, 61) / FPS, np.full(20, np.radians(70))]
    X = _path(np.stack([x, 0 * x, 0 * x], 1), turn)
    keys = keyframes(X, FPS, KeyframeConfig())
    expected_distance = [0, 15, 30, 75]  # 5 cm, 10 cm, and back 5 cm from the keyframe at 10 cm
    expected_turn, angle = [], np.degrees(turn)
    for _ in range(3):  # each 20° on from the last keyframe's angle
        start = angle[expected_turn[-1]] if expected_turn else 0.0
        expected_turn.append(int(np.argmax(angle - start >= 20.0)))
    assert keys[:4].tolist() == expected_distance
    assert abs(keys[4] - 81) <= 3  # the stop after going back
    assert keys[5:8].tolist() == expected_turn
    assert abs(keys[-2] - 171) <= 3 and keys[-1] == len(X) - 1  # the turn stops; the last frame
    assert len(keys) == 4 + 1 + 3 + 2


def test_a_reversal_without_a_stop_is_a_keyframe():
    x = np.r_[np.arange(20) * 0.2 / FPS, (20 - np.arange(20)) * 0.2 / FPS]  # 20 cm/s out and straight back
    keys = keyframes(_path(np.stack([x, 0 * x, 0 * x], 1)), FPS, KeyframeConfig(stop_m_s=0.0))
    assert np.min(np.abs(keys[1:-1] - 20)) <= 3


def test_end_state_marks_the_last_keyframes():
    labels = end_state(10, np.array([0, 3, 6, 9]), 2)
    assert labels.tolist() == [False] * 6 + [True] * 4


@pytest.mark.parametrize("task", list(TASKS))
def test_grasp_and_release_from_noisy_tracks(task):
    """Grasp where the source starts to move and release where it comes to rest, within 3 frames."""
    rng = np.random.default_rng(7)
    spec = TASKS[task]
    source, target = task_objects(spec)
    for _ in range(3):
        motion = plan_demo(spec, source, target, rng, FPS)
        X_WT = np.repeat(motion.X_TabT[None], len(motion.times), 0)
        X_WS_true = X_WT @ motion.X_TS
        X_WS = savgol_se3(_noisy(X_WS_true, rng, 0.0008, 0.8))  # about the tracker's jitter
        X_TS = savgol_se3(invert(X_WT) @ X_WS)
        segments = find_segments(X_WS, X_TS, FPS, up_W=UP)
        starts = min(v[0] for v in motion.segments.values())
        stops = max(v[1] for v in motion.segments.values())
        assert len(segments) == 1
        assert abs(segments[0].grasp - starts) <= 3, (segments[0].grasp, starts)
        assert abs(segments[0].release - stops) <= 3, (segments[0].release, stops)


def _mug_demo(rng) -> tuple[np.ndarray, np.ndarray, int]:
    """A mug-on-coaster demo with the tracker's jitter: X_WT (N, 4, 4), X_WS (N, 4, 4), the frame it stops."""
    spec = TASKS["mug-on-coaster"]
    motion = plan_demo(spec, *task_objects(spec), rng, FPS)
    X_WT = np.repeat(motion.X_TabT[None], len(motion.times), 0)
    X_WS = _noisy(X_WT @ motion.X_TS, rng, 0.0008, 0.8)
    return X_WT, X_WS, max(v[1] for v in motion.segments.values())


def _release(X_WT: np.ndarray, X_WS: np.ndarray) -> int:
    X_WS = savgol_se3(X_WS)
    segments = find_segments(X_WS, savgol_se3(invert(X_WT) @ X_WS), FPS, up_W=UP)
    assert len(segments) == 1
    return segments[0].release


def test_a_near_symmetric_sources_estimated_turn_swinging_after_release_is_no_motion():
    """The estimate of a set-down mug turning 90° about its axis as the leaving hand uncovers its handle
    (the tracker changing its mind) leaves the release where the mug stopped."""
    rng = np.random.default_rng(11)
    for _ in range(3):
        X_WT, X_WS, stop = _mug_demo(rng)
        swing = (
            np.clip((np.arange(len(X_WS)) - stop - 8) / 10, 0, 1) * np.pi / 2
        )  # over 1/3 s, from 8 frames on
        X_WS[:, :3, :3] = X_WS[:, :3, :3] @ Rotation.from_rotvec(swing[:, None] * [0, 0, 1]).as_matrix()
        assert abs(_release(X_WT, X_WS) - stop) <= 3


def test_the_leaving_hand_dragging_the_estimate_away_and_back_is_no_motion():
    """After the set-down the estimate is dragged 2.5 cm after the leaving hand and springs back within
    0.4 s: the release stays where the mug stopped."""
    rng = np.random.default_rng(12)
    for _ in range(3):
        X_WT, X_WS, stop = _mug_demo(rng)
        t = np.arange(len(X_WS)) - stop - 8
        bump = np.where((t >= 0) & (t <= 12), np.sin(np.pi * np.clip(t, 0, 12) / 12), 0.0)
        X_WS[:, :3, 3] += 0.025 * bump[:, None] * np.array([-0.8, 0.0, 0.6])
        assert abs(_release(X_WT, X_WS) - stop) <= 3


def test_the_closing_hand_pulling_the_estimate_sideways_before_the_lift_is_no_motion():
    """As the hand closes on the mug its estimate swings 8 mm sideways and back (over 0.4 s, ending as the
    lift begins): the grasp stays where the mug starts to rise."""
    rng = np.random.default_rng(13)
    spec = TASKS["mug-on-coaster"]
    for _ in range(3):
        motion = plan_demo(spec, *task_objects(spec), rng, FPS)
        X_WT = np.repeat(motion.X_TabT[None], len(motion.times), 0)
        X_WS = _noisy(X_WT @ motion.X_TS, rng, 0.0008, 0.8)
        start = min(v[0] for v in motion.segments.values())
        t = np.arange(len(X_WS)) - start + 12
        swing = np.where((t >= 0) & (t <= 12), np.sin(np.pi * np.clip(t, 0, 12) / 12), 0.0)
        X_WS[:, :3, 3] += 0.008 * swing[:, None] * np.array([0.6, -0.8, 0.0])
        X_WS = savgol_se3(X_WS)
        segments = find_segments(X_WS, savgol_se3(invert(X_WT) @ X_WS), FPS, up_W=UP)
        assert len(segments) == 1 and abs(segments[0].grasp - start) <= 3, (segments[0].grasp, start)


def test_speeds_of_a_known_motion():
    s = np.arange(60) / FPS
    X = _path(np.stack([0.1 * s, 0 * s, 0 * s], 1), np.radians(30) * s)
    linear, angular = speeds(X, FPS)
    assert np.allclose(linear, 0.1, atol=1e-9) and np.allclose(np.degrees(angular), 30, atol=1e-6)


def test_a_still_target_keeps_one_pose_through_a_wavering_of_its_estimate():
    """A symmetric target whose estimated yaw wanders 60° over the video and whose position is pulled 2 cm
    for 8 frames (a plant going in) keeps one pose throughout: the stays on either side are one."""
    rng = np.random.default_rng(4)
    positions = np.tile([0.1, 0.2, 0.0], (150, 1))
    positions[120:128, 0] += 0.02
    estimate = _noisy(_path(positions, np.radians(np.linspace(0, 60, 150))), rng)
    used, moving = robust_target(estimate, np.ones(150, bool), 0.015, np.radians(5), 15)
    apart = np.degrees(rotation_distance(used[:, :3, :3], used[:1, :3, :3]))
    assert not moving.any() and apart.max() < 1e-6
    assert np.linalg.norm(used[:, :3, 3] - [0.1, 0.2, 0.0], axis=1).max() < 0.002


def test_a_turn_of_the_estimate_without_displacement_is_not_a_motion():
    """A still target whose estimated yaw flips (a handle coming into view) keeps one pose."""
    rng = np.random.default_rng(2)
    yaw = np.r_[np.zeros(80), np.full(70, np.pi / 2)]
    estimate = _noisy(_path(np.tile([0.1, 0.2, 0.0], (150, 1)), yaw), rng)
    used, moving = robust_target(estimate, np.ones(150, bool), 0.015, np.radians(5), 15)
    turned = np.degrees(rotation_distance(used[:, :3, :3], np.eye(3)[None]))
    assert not moving.any() and turned.max() < 0.5  # the longer stretch (yaw 0) wins
