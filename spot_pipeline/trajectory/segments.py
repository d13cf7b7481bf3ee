"""The manipulation segment of an action-less video: grasp where the source starts to move in the
world, release where it comes to rest relative to the target."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spot_pipeline.geometry import rotation_distance
from spot_pipeline.trajectory.canonical import average_pose
from spot_pipeline.trajectory.filters import runs, speeds

SPEED_WINDOW = 9  # frames of the Savitzky–Golay derivative
NOISE_MARGIN = 1.5  # a pace within this factor of the resting pace is noise, not slowing down
MIN_PACE = 0.5  # and so is one under this share of the still speed (a held, hidden object rests exactly)


@dataclass
class SegmentConfig:
    """When the source counts as moved, and as still (speeds are local, so slow tracking drift of a
    resting object is not mistaken for a grasp)."""

    # Translation decides; turns count only when large, because the estimated turn of a near-symmetric
    # object (a mug whose handle the hand covers, a plate) jumps while the object itself rests.
    move_m: float = 0.02  # the source has surely moved once this far from where it rested
    move_deg: float = 45.0  # ... or turned this far; a rest holds no turn farther than this from its end
    still_m_s: float = 0.03  # below this speed it is at rest
    # After the release the source stays this close (and settle_deg) to its rest. The turn is loose: the
    # estimate of a resting mug turns as the leaving hand uncovers its handle.
    settle_m: float = 0.005
    settle_deg: float = 45.0
    rest_frames: int = 8  # frames that define a rest pose (and the shortest rest at the video's end)
    min_rest_s: float = 3.0  # a rest this long ends a manipulation; a shorter pause (a pour) does not
    blip_frames: int = 3  # a rest broken by this few moving frames (tracking noise) is still a rest


@dataclass
class Segment:
    """One manipulation: frames [grasp, release] and the stage it is, in order."""

    grasp: int
    release: int
    stage: int


def find_segments(
    X_WS: np.ndarray, X_TS: np.ndarray, fps: float, config: SegmentConfig | None = None
) -> list[Segment]:
    """Manipulations in a demo from the smoothed source poses in the world and in the target frame
    (each (N, 4, 4)): each starts where the source leaves its rest pose in the world and ends where it
    has come to rest in the target frame; the next one is looked for after that."""
    config = config or SegmentConfig()
    still_world, _ = _still(X_WS, fps, config)
    still_target, pace_target = _still(X_TS, fps, config)
    segments, start, n = [], 0, len(X_WS)
    while start < n - config.rest_frames:
        moved = _first_moved(X_WS, start, config)
        if moved is None:
            break
        before = np.nonzero(still_world[start:moved])[0]
        grasp = start + (int(before[-1]) if len(before) else 0)
        rest_start, rest_end = _release(X_TS, still_target, moved, fps, config)
        release = min(_settled(X_TS, rest_start, rest_end, config), rest_end - 1)
        # Still slowing down: on to where the pace reaches the rest's own noise.
        floor = max(
            NOISE_MARGIN
            * float(np.median(pace_target[max(rest_end - config.rest_frames, rest_start) : rest_end])),
            MIN_PACE,
        )
        while (
            release < rest_end - 1
            and pace_target[release] > floor
            and pace_target[release + 1] < pace_target[release]
        ):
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


def _first_moved(X: np.ndarray, start: int, config: SegmentConfig) -> int | None:
    """First frame after start that lies surely away from the rest pose at start."""
    rest = average_pose(X[start : start + config.rest_frames])
    metres = np.linalg.norm(X[start:, :3, 3] - rest[:3, 3], axis=1)
    degrees = np.degrees(rotation_distance(X[start:, :3, :3], rest[:3, :3]))
    moved = np.nonzero((metres > config.move_m) | (degrees > config.move_deg))[0]
    return None if len(moved) == 0 else start + int(moved[0])


def _release(
    X: np.ndarray, still: np.ndarray, moved: int, fps: float, config: SegmentConfig
) -> tuple[int, int]:
    """The rest [start, end) after `moved` that ends the manipulation: the first run of still frames
    that lasts min_rest_s (or to the video's end, if at least rest_frames long) once the frames turned
    more than move_deg from where it ends are cut off its start (a kettle held still while pouring is
    not at rest); else the video's last frame."""
    n = len(still)
    hold = max(round(config.min_rest_s * fps), config.rest_frames)
    for i, end in runs(still, moved):
        rest = average_pose(X[max(end - config.rest_frames, i) : end])
        turned = np.nonzero(rotation_distance(X[i:end, :3, :3], rest[:3, :3]) > np.radians(config.move_deg))[
            0
        ]
        start = i + (int(turned[-1]) + 1 if len(turned) else 0)
        if end - start >= hold or (end == n and end - start >= config.rest_frames):
            return start, end
    return n - 1, n


def _settled(X: np.ndarray, start: int, end: int, config: SegmentConfig) -> int:
    """The first frame of the rest [start, end) from which the poses stay within settle_m and settle_deg
    of where the rest ends: a slow last drop is still motion."""
    rest = average_pose(X[max(end - config.rest_frames, start) : end])
    metres = np.linalg.norm(X[start:end, :3, 3] - rest[:3, 3], axis=1)
    degrees = np.degrees(rotation_distance(X[start:end, :3, :3], rest[:3, :3]))
    away = np.nonzero((metres > config.settle_m) | (degrees > config.settle_deg))[0]
    return start + (int(away[-1]) + 1 if len(away) else 0)
