"""Keyframes (SPOT's rule): the first frame; then a frame whenever the pose is 5 cm or 20° from the last
keyframe, or the motion stops or reverses; the last frame. End-state labels on the last keyframes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spot_pipeline.geometry import rotation_distance
from spot_pipeline.trajectory.filters import speeds


@dataclass
class KeyframeConfig:
    """The distance rule, the stop/reversal rule and its debouncing, and the end-state labels."""

    translation_m: float = 0.05
    rotation_deg: float = 20.0
    stop_m_s: float = 0.03  # slower than this (and stop_deg_s) after moving faster than move_m_s: a stop
    stop_deg_s: float = 10.0
    move_m_s: float = 0.08
    move_deg_s: float = 25.0
    reverse_deg: float = 120.0  # the direction of travel turning by more than this: a reversal
    min_gap: int = 5  # frames between keyframes that a stop or reversal needs (debouncing)
    end_state_keyframes: int = 1  # the last this many keyframes (and the frames after them) are the end


def keyframes(X: np.ndarray, fps: float, config: KeyframeConfig | None = None) -> np.ndarray:
    """Indices of the keyframes of a trajectory (N, 4, 4) sampled at fps (always 0 and N − 1)."""
    config = config or KeyframeConfig()
    n = len(X)
    if n <= 1:
        return np.arange(n)
    linear, angular = speeds(X, fps)
    angular = np.degrees(angular)
    velocity = np.gradient(X[:, :3, 3], axis=0)  # (N, 3) per-frame displacement
    direction = velocity / np.maximum(np.linalg.norm(velocity, axis=1, keepdims=True), 1e-12)
    travelling = linear >= config.move_m_s
    keys, last, moving = [0], 0, False
    for i in range(1, n - 1):
        far = (
            np.linalg.norm(X[i, :3, 3] - X[last, :3, 3]) >= config.translation_m
            or np.degrees(rotation_distance(X[i, :3, :3], X[last, :3, :3])) >= config.rotation_deg
        )
        event = False
        if moving and linear[i] < config.stop_m_s and angular[i] < config.stop_deg_s:
            event, moving = True, False  # the motion stops
        elif linear[i] >= config.move_m_s or angular[i] >= config.move_deg_s:
            moving = True
        back = i - config.min_gap
        if back >= 0 and travelling[i] and travelling[back]:
            turned = np.degrees(np.arccos(np.clip(direction[i] @ direction[back], -1.0, 1.0)))
            event |= turned > config.reverse_deg  # the travel reverses without stopping
        if far or (event and i - last >= config.min_gap):
            keys.append(i)
            last = i
    keys.append(n - 1)
    return np.array(keys)


def end_state(n: int, keys: np.ndarray, positives: int) -> np.ndarray:
    """(N,) bool: frames from the first of the last `positives` keyframes on are the task's end state."""
    if positives <= 0 or len(keys) == 0:
        return np.zeros(n, bool)
    first = keys[max(len(keys) - positives, 0)]
    out = np.zeros(n, bool)
    out[first:] = True
    return out
