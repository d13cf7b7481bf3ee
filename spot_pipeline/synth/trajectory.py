"""Motion models: minimum-jerk segments through key poses, hand tremor, smooth random drift."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import interpolate


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling of s ∈ [0, 1]: zero velocity and acceleration at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


@dataclass
class KeyPose:
    """A pose to reach, and how long the move to it takes (seconds)."""

    X: np.ndarray
    duration: float
    label: str = ""


def key_pose_times(keys: list[KeyPose], t0: float) -> np.ndarray:
    """Arrival time of each key pose; the first key is held at t0."""
    return t0 + np.cumsum([0.0] + [k.duration for k in keys[1:]])


def sample_key_poses(keys: list[KeyPose], t0: float, times: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) at `times`: min-jerk between consecutive keys, held before and after."""
    arrivals = key_pose_times(keys, t0)
    out = np.empty((len(times), 4, 4))
    for i, t in enumerate(times):
        j = int(np.searchsorted(arrivals, t, side="right"))
        if j == 0:
            out[i] = keys[0].X
        elif j >= len(keys):
            out[i] = keys[-1].X
        else:
            s = (t - arrivals[j - 1]) / (arrivals[j] - arrivals[j - 1])
            out[i] = interpolate(keys[j - 1].X, keys[j].X, float(min_jerk(s)))
    return out


def band_limited_noise(rng: np.random.Generator, n: int, dims: int, sigma_frames: float) -> np.ndarray:
    """Smooth zero-mean noise (n, dims) with unit standard deviation per dimension."""
    white = rng.normal(size=(n + int(8 * sigma_frames) + 2, dims))
    smooth = gaussian_filter1d(white, sigma_frames, axis=0, mode="wrap")[:n]
    smooth -= smooth.mean(axis=0)
    return smooth / np.maximum(smooth.std(axis=0), 1e-12)


def tremor(
    rng: np.random.Generator,
    n: int,
    fps: float,
    translation_m: float = 0.0005,
    rotation_rad: float = np.radians(0.25),
) -> np.ndarray:
    """Hand tremor as small body-frame perturbations (n, 4, 4): about 1 mm and 0.5° at peaks."""
    noise = band_limited_noise(rng, n, 6, sigma_frames=max(fps / 15.0, 1.0))
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(noise[:, :3] * rotation_rad).as_matrix()
    out[:, :3, 3] = noise[:, 3:] * translation_m
    return out


def smooth_drift(
    rng: np.random.Generator,
    times: np.ndarray,
    amplitude: float,
    periods: tuple[float, float] = (3.0, 9.0),
    dims: int = 3,
) -> np.ndarray:
    """Slow drift (N, dims): a few random sinusoids per axis with the given period range."""
    out = np.zeros((len(times), dims))
    for d in range(dims):
        for _ in range(3):
            period = rng.uniform(*periods)
            out[:, d] += rng.uniform(0.3, 1.0) * np.sin(
                2 * np.pi * times / period + rng.uniform(0, 2 * np.pi)
            )
    return out * amplitude / 2.0
