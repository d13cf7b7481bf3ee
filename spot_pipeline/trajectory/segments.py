"""The manipulation segment of an action-less video: grasp where the source starts to move in the
world, release where it comes to rest relative to the target."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spot_pipeline.geometry import rotation_distance
from spot_pipeline.trajectory.canonical import WORLD_UP, average_pose, axis_lean
from spot_pipeline.trajectory.filters import runs, speeds

SPEED_WINDOW = 9  # frames of the Savitzky–Golay derivative
NOISE_MARGIN = 1.5  # a pace within this factor of the resting pace is noise, not slowing down
MIN_PACE = 1 / 4  # and so is one under this share of the still speed (a held, hidden object rests exactly)
EXCURSION_RATIO = 2.0  # an excursion goes at least this much farther out than where it ends


@dataclass
class SegmentConfig:
    """When the source counts as moved, and as still (speeds are local, so slow tracking drift of a
    resting object is not mistaken for a grasp)."""

    # Translation decides; turns count only when large, because the estimated turn of a near-symmetric
    # object (a mug whose handle the hand covers, a plate) jumps while the object itself rests.
    move_m: float = 0.02  # the source has surely moved once this far from where it rested
    move_deg: float = 45.0  # ... or tilted this far; a rest holds no tilt farther than this from its end
    still_m_s: float = 0.03  # below this speed it is at rest
    # After the release the source stays this close to its rest in height (settle_m) and across
    # (settle_across_m), and tilts no more than settle_deg. A set-down ends in height, so height is held
    # tight (a plate's last 8 mm onto its shelf is motion); across is looser, because a hand still on
    # an object hidden deep in a vase biases its estimate sideways by up to a centimetre.
    settle_m: float = 0.005
    settle_across_m: float = 0.01
    settle_deg: float = 45.0
    rest_frames: int = 8  # frames that define a rest pose (and the shortest rest at the video's end)
    min_rest_s: float = 3.0  # a rest this long ends a manipulation; a shorter pause (a pour) does not
    blip_frames: int = 3  # a rest broken by this few moving frames (tracking noise) is still a rest
    # In the target frame, a rest broken for up to this long by a motion out and back (`_excursions`)
    # is still a rest: the leaving hand dragging the estimate, not the object moving.
    excursion_s: float = 1.0


@dataclass
class Segment:
    """One manipulation: frames [grasp, release] and the stage it is, in order."""

    grasp: int
    release: int
    stage: int


def find_segments(
    X_WS: np.ndarray,
    X_TS: np.ndarray,
    fps: float,
    config: SegmentConfig | None = None,
    up_W: np.ndarray = WORLD_UP,
) -> list[Segment]:
    """Manipulations in a demo from the smoothed source poses in the world and in the target frame
    (each (N, 4, 4)): each starts where the source leaves its rest pose in the world and ends where it
    has come to rest in the target frame; the next one is looked for after that.

    A rest's turns are tilts: how far the source's axis that points up at the rest (`up_W` in the
    world) leans from where it points then. A turn about that axis is the estimate of a near-symmetric
    object (a mug whose handle the hand uncovers, a plant) changing its mind, not the object moving."""
    config = config or SegmentConfig()
    still_target, _ = _still(X_TS, fps, config)
    excursions = _excursions(X_TS, still_target, round(config.excursion_s * fps), config)
    still_target |= excursions
    segments, start, n = [], 0, len(X_WS)
    while start < n - config.rest_frames:
        rest_W = average_pose(X_WS[start : start + config.rest_frames])  # where the source rests at start
        moved = _first_moved(X_WS, start, rest_W, up_W, excursions, config)
        if moved is None:
            break
        still_world, _ = _still(_along_departure(X_WS, rest_W[:3, 3], moved, config), fps, config)
        before = np.nonzero(still_world[start:moved])[0]
        grasp = start + (int(before[-1]) if len(before) else 0)
        rest_start, rest_end = _release(X_TS, X_WS, up_W, still_target, moved, fps, config)
        rest, up_S = _rest_and_up(X_TS, X_WS, up_W, rest_start, rest_end, config)
        release = min(_settled(X_TS, rest, up_S, rest_start, rest_end, excursions, config), rest_end - 1)
        # Still slowing down: on to where the pace reaches the rest's own noise.
        pace_target = _settling_pace(X_TS, rest, up_S, fps, config)
        floor = max(
            NOISE_MARGIN
            * float(np.median(pace_target[max(rest_end - config.rest_frames, rest_start) : rest_end])),
            MIN_PACE,
        )
        while release < rest_end - 1 and pace_target[release] > floor:
            release += 1
        segments.append(Segment(grasp, release, len(segments)))
        start = release + 1
    return segments


def _still(X: np.ndarray, fps: float, config: SegmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool: at rest, with blips of up to config.blip_frames moving frames (noise) closed; and the
    pace (N,): the speed relative to the still threshold."""
    linear, _ = speeds(X, fps, SPEED_WINDOW)
    pace = linear / config.still_m_s  # (N,) speed relative to the still threshold
    # Translation only: the estimated turn of a resting near-symmetric object (a mug whose handle the
    # hand uncovers) swings fast; large turns are caught by the rest pose test instead.
    still = linear <= config.still_m_s
    out, n = still.copy(), len(still)
    for i, end in runs(~still):
        # At the ends of the video the one-sided speed estimates are noisy: half a smoothing window more.
        allowed = config.blip_frames if i > 0 and end < n else config.blip_frames + SPEED_WINDOW // 2
        if end - i <= allowed:
            out[i:end] = True
    return out, pace


def _along_departure(X: np.ndarray, rest: np.ndarray, moved: int, config: SegmentConfig) -> np.ndarray:
    """Poses (N, 4, 4) moved only along the way the source left its rest position (3,) (to where it is at
    `moved`), so that the grasp's speed is the departure's: the estimate of an object under a closing
    hand jitters sideways by millimetres while the object itself has not begun to move. A departure
    that is mostly a tilt has no such way; then the poses are kept as they are."""
    way = X[moved, :3, 3] - rest
    if np.linalg.norm(way) < config.move_m / 2:
        return X
    way /= np.linalg.norm(way)
    out = X.copy()
    out[:, :3, 3] = ((X[:, :3, 3] - rest) @ way)[:, None] * way  # (N, 3)
    return out


def _settling_pace(
    X: np.ndarray, rest: np.ndarray, up_S: np.ndarray, fps: float, config: SegmentConfig
) -> np.ndarray:
    """(N,) the speed in the target frame relative to the still threshold, with motion across the world's
    up at the rest (its pose and up axis from `_rest_and_up`) weighed as much less as settle_m is less
    than settle_across_m: a set-down ends in height, and the estimate of a let-go object drifts sideways."""
    up_T, rise, across = _rise_and_across(X, rest, up_S)
    weighed = X.copy()
    weighed[:, :3, 3] = rise[:, None] * up_T + across * (config.settle_m / config.settle_across_m)
    linear, _ = speeds(weighed, fps, SPEED_WINDOW)
    return linear / config.still_m_s


def _excursions(X: np.ndarray, still: np.ndarray, longest: int, config: SegmentConfig) -> np.ndarray:
    """(N,) bool: the frames of moving runs inside the video, at most `longest` frames long, that go
    out and come back: the still frame after lies within move_m and move_deg of the one before, and
    the run's farthest point from it lies EXCURSION_RATIO times farther than that. A short slow move
    (a mug's last set-down) only goes."""
    out, n = np.zeros(len(still), bool), len(still)
    moving = ~still
    for i, end in runs(still):  # a motion paused for a blip's length is one motion
        if i > 0 and end < n and end - i <= config.blip_frames:
            moving[i:end] = True
    for i, end in runs(moving):
        if i == 0 or end == n or end - i > longest:
            continue
        metres = float(np.linalg.norm(X[end, :3, 3] - X[i - 1, :3, 3]))
        degrees = float(np.degrees(rotation_distance(X[end, :3, :3], X[i - 1, :3, :3])))
        out_m = float(np.linalg.norm(X[i:end, :3, 3] - X[end, :3, 3], axis=1).max())
        if metres <= config.move_m and degrees <= config.move_deg and out_m >= EXCURSION_RATIO * metres:
            out[i:end] = True
    return out


def _first_moved(
    X: np.ndarray,
    start: int,
    rest: np.ndarray,
    up_W: np.ndarray,
    excursions: np.ndarray,
    config: SegmentConfig,
) -> int | None:
    """First frame after start that lies surely away from the rest pose (4, 4) at start (world poses X):
    moved move_m, or tilted move_deg (a turn about the up axis is the estimate of a near-symmetric
    object), outside the excursions (N,) of the estimate after a leaving hand."""
    metres = np.linalg.norm(X[start:, :3, 3] - rest[:3, 3], axis=1)
    degrees = np.degrees(axis_lean(X[start:, :3, :3], rest[:3, :3].T @ up_W, up_W))
    moved = np.nonzero(((metres > config.move_m) | (degrees > config.move_deg)) & ~excursions[start:])[0]
    return None if len(moved) == 0 else start + int(moved[0])


def _release(
    X: np.ndarray,
    X_WS: np.ndarray,
    up_W: np.ndarray,
    still: np.ndarray,
    moved: int,
    fps: float,
    config: SegmentConfig,
) -> tuple[int, int]:
    """The rest [start, end) after `moved` that ends the manipulation: the first run of still frames
    that lasts min_rest_s (or to the video's end, if at least rest_frames long) once the frames tilted
    more than move_deg from where it ends are cut off its start (a kettle held still while pouring is
    not at rest); else the video's last frame."""
    n = len(still)
    hold = max(round(config.min_rest_s * fps), config.rest_frames)
    for i, end in runs(still, moved):
        rest, up_S = _rest_and_up(X, X_WS, up_W, i, end, config)
        turned = np.nonzero(
            axis_lean(X[i:end, :3, :3], up_S, rest[:3, :3] @ up_S) > np.radians(config.move_deg)
        )[0]
        start = i + (int(turned[-1]) + 1 if len(turned) else 0)
        if end - start >= hold or (end == n and end - start >= config.rest_frames):
            return start, end
    return n - 1, n


def _rest_and_up(
    X: np.ndarray, X_WS: np.ndarray, up_W: np.ndarray, start: int, end: int, config: SegmentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The pose (4, 4) where the rest [start, end) ends (poses X (N, 4, 4) in the target frame), and the
    source's axis (3,) that points up in the world there (X_WS (N, 4, 4))."""
    last = slice(max(end - config.rest_frames, start), end)
    return average_pose(X[last]), average_pose(X_WS[last])[:3, :3].T @ up_W


def _rise_and_across(
    X: np.ndarray, rest: np.ndarray, up_S: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The world's up in the target frame (3,) at the rest pose (4, 4) whose up axis is up_S (3,), and
    how far poses X (M, 4, 4) lie from that rest along it (M,) and across it (M, 3)."""
    up_T = rest[:3, :3] @ up_S
    offset = X[:, :3, 3] - rest[:3, 3]  # (M, 3)
    rise = offset @ up_T
    return up_T, rise, offset - rise[:, None] * up_T


def _settled(
    X: np.ndarray,
    rest: np.ndarray,
    up_S: np.ndarray,
    start: int,
    end: int,
    excursions: np.ndarray,
    config: SegmentConfig,
) -> int:
    """The first frame of the rest [start, end) from which the poses, excursions aside, stay within
    settle_m in height, settle_across_m across and settle_deg of tilt of where the rest ends (its pose and
    up axis from `_rest_and_up`): a slow last drop is still motion."""
    up_T, rise, across = _rise_and_across(X[start:end], rest, up_S)
    across = np.linalg.norm(across, axis=1)
    degrees = np.degrees(axis_lean(X[start:end, :3, :3], up_S, up_T))
    away = (
        (np.abs(rise) > config.settle_m) | (across > config.settle_across_m) | (degrees > config.settle_deg)
    )
    away = np.nonzero(away & ~excursions[start:end])[0]
    return start + (int(away[-1]) + 1 if len(away) else 0)
