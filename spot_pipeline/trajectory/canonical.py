"""The target frame: a robust target pose (averaged while it stands still) and the source in it."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert, rotation_distance


def average_pose(X: np.ndarray) -> np.ndarray:
    """The mean of poses (N, 4, 4): mean translation, chordal L2 mean rotation."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(X[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = X[:, :3, 3].mean(axis=0)
    return out


def static_runs(
    X: np.ndarray, good: np.ndarray, tol_m: float, tol_rad: float, min_frames: int
) -> list[tuple[int, int]]:
    """Runs [start, end) of at least min_frames in which the good poses (N, 4, 4) stay within tol of the
    run's own average: where an object stands still."""
    runs, start, n = [], 0, len(X)
    while start < n:
        end = start + 1
        while end < n:
            inside = np.arange(start, end + 1)[good[start : end + 1]]
            if len(inside) == 0:
                end += 1
                continue
            mean = average_pose(X[inside])
            far_m = np.linalg.norm(X[inside, :3, 3] - mean[:3, 3], axis=1).max()
            far_rad = rotation_distance(X[inside, :3, :3], mean[:3, :3]).max()
            if far_m > tol_m or far_rad > tol_rad:
                break
            end += 1
        if end - start >= min_frames and good[start:end].sum() >= min_frames // 2:
            runs.append((start, end))
            start = end
        else:
            start += 1
    return runs


WAVER_RUNS = 4  # a target's estimate away and back within this many shortest runs did not move


def robust_target(
    X_WT: np.ndarray, good: np.ndarray, tol_m: float, tol_rad: float, min_frames: int
) -> tuple[np.ndarray, np.ndarray]:
    """The target pose per frame (N, 4, 4) to express the source in, and which frames it moves in (N,).

    While the target stays in place it keeps one pose, the average over the longest stretch in which
    its orientation held too: a turn of the estimate without any displacement (a mug whose handle
    came into view) is the tracker changing its mind, not the target moving; so is a short stretch of
    the estimate away and back. Where it moves, the per-frame pose is used.
    """
    out = X_WT.copy()
    moving = np.ones(len(X_WT), bool)
    runs = _join_in_place(X_WT, good, static_runs(X_WT, good, tol_m, np.inf, min_frames), tol_m, min_frames)
    for start, end in runs:
        held = static_runs(X_WT[start:end], good[start:end], tol_m, tol_rad, min(min_frames, end - start))
        a, b = max(held, key=lambda run: run[1] - run[0]) if held else (0, end - start)
        inside = np.arange(start + a, start + b)[good[start + a : start + b]]
        out[start:end] = average_pose(X_WT[inside])
        moving[start:end] = False
    # A stretch that leaves the target where it was, or a short one that ends the video, is the estimate
    # wavering (the source in front of it, the view leaving it), not the target moving: it keeps the
    # pose of the run beside it. Only a stretch of a few runs' length is taken for wavering.
    edges = [(0, 0), *runs, (len(X_WT), len(X_WT))]
    for (_, gap_start), (gap_end, _) in itertools.pairwise(edges):
        at_end = gap_start == 0 or gap_end == len(X_WT)
        longest = min_frames if at_end else WAVER_RUNS * min_frames
        if not 0 < gap_end - gap_start < longest or len(runs) == 0:
            continue
        before = out[gap_start - 1] if gap_start > 0 else None
        after = out[gap_end] if gap_end < len(X_WT) else None
        if before is not None and after is not None:
            apart = np.linalg.norm(before[:3, 3] - after[:3, 3])
            if apart > tol_m or rotation_distance(before[None, :3, :3], after[None, :3, :3])[0] > tol_rad:
                continue  # a quick move from one place to another
        out[gap_start:gap_end] = before if before is not None else after
        moving[gap_start:gap_end] = False
    return out, moving


def _join_in_place(
    X_WT: np.ndarray, good: np.ndarray, runs: list[tuple[int, int]], tol_m: float, min_frames: int
) -> list[tuple[int, int]]:
    """Static runs with the wavering between them joined: two runs a few runs' length apart (the source
    going in front of the target) whose average positions lie within tol_m are one stay in one place,
    whatever the turn of the estimate on either side (a vase's yaw wanders as a plant goes in)."""
    out: list[tuple[int, int]] = []
    for start, end in runs:
        if out and start - out[-1][1] < WAVER_RUNS * min_frames:
            a, b = out[-1]
            before = X_WT[a:b, :3, 3][good[a:b]].mean(axis=0)
            here = X_WT[start:end, :3, 3][good[start:end]].mean(axis=0)
            if np.linalg.norm(before - here) <= tol_m:
                out[-1] = (a, end)
                continue
        out.append((start, end))
    return out


def source_in_target(X_WT: np.ndarray, X_WS: np.ndarray) -> np.ndarray:
    """X_TS = X_WT⁻¹ · X_WS per frame (N, 4, 4)."""
    return invert(X_WT) @ X_WS


def tilt(X_TS: np.ndarray) -> np.ndarray:
    """Angle (N,) radians between the source's z axis and the target's: how far it leans."""
    return np.arccos(np.clip(X_TS[:, 2, 2], -1.0, 1.0))


def axis_lean(R: np.ndarray, axis: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Angle (N,) radians between an object's axis (3,), turned by each rotation of R (N, 3, 3), and
    `up` (3,): how far that axis leans."""
    return np.arccos(np.clip(R @ axis @ up, -1.0, 1.0))


WORLD_UP = np.array([0.0, 1.0, 0.0])  # ARKit's world: +Y against gravity


def turn_upright(
    X_WT: np.ndarray, z_range: tuple[float, float], up_W: np.ndarray = WORLD_UP
) -> tuple[np.ndarray, bool]:
    """A target registered upside down, turned over: when its frame's z axis points down in the world
    (median over the frames), the frame is flipped through the middle of the mesh's z extent. A flat,
    top-bottom symmetric target (a coaster) fits its depth equally well either way up, while a table
    object's frame has z up (a reconstructed mesh's z is the table normal)."""
    if np.median(X_WT[:, :3, 2] @ up_W) > -0.5:
        return X_WT, False
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[2, 3] = z_range[0] + z_range[1]  # z ↦ z_min + z_max − z: the mesh's extent onto itself
    return X_WT @ flip, True
