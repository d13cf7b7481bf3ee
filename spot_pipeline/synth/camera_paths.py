"""Camera motion of a phone held by a person: handheld drift and jitter, scan orbits, ARKit error."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.camera import look_at
from spot_pipeline.synth.trajectory import band_limited_noise, smooth_drift

WORLD_UP = np.array([0.0, 1.0, 0.0])  # ARKit's gravity-aligned world


def _spherical(
    centre: np.ndarray, X_WTab: np.ndarray, distance: float, azimuth: float, elevation: float
) -> np.ndarray:
    """A point at (distance, azimuth, elevation) from centre, angles in the table frame."""
    local = distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    return centre + X_WTab[:3, :3] @ local


def _shake(
    rng: np.random.Generator, X_WC: np.ndarray, fps: float, translation: float, rotation: float
) -> np.ndarray:
    """Add hand-shake jitter (translation metres, rotation radians, both about one sigma)."""
    n = len(X_WC)
    noise = band_limited_noise(rng, n, 6, sigma_frames=max(fps / 20.0, 0.7))
    out = X_WC.copy()
    out[:, :3, :3] = X_WC[:, :3, :3] @ Rotation.from_rotvec(noise[:, :3] * rotation).as_matrix()
    out[:, :3, 3] += noise[:, 3:] * translation
    return out


def handheld_path(
    rng: np.random.Generator,
    times: np.ndarray,
    centre: np.ndarray,
    X_WTab: np.ndarray,
    distance: float,
    azimuth: float,
    elevation: float,
    fps: float,
    static: bool = False,
) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4), OpenCV axes, looking at `centre` from a held phone."""
    eye0 = _spherical(centre, X_WTab, distance, azimuth, elevation)
    if static:
        return np.repeat(look_at(eye0, centre, WORLD_UP)[None], len(times), axis=0)
    eyes = eye0 + smooth_drift(rng, times, amplitude=0.035)
    targets = centre + smooth_drift(rng, times, amplitude=0.015)
    X = np.stack([look_at(e, c, WORLD_UP) for e, c in zip(eyes, targets, strict=True)])
    roll = smooth_drift(rng, times, amplitude=np.radians(3.0), dims=1)[:, 0]
    X[:, :3, :3] = X[:, :3, :3] @ Rotation.from_rotvec(np.outer(roll, [0, 0, 1])).as_matrix()
    return _shake(rng, X, fps, translation=0.0012, rotation=np.radians(0.15))


def orbit_path(
    rng: np.random.Generator,
    times: np.ndarray,
    centre: np.ndarray,
    X_WTab: np.ndarray,
    radius: float,
    fps: float,
    turns: float = 1.15,
) -> np.ndarray:
    """An object-scan orbit: one turn and a bit around centre, elevation waving 20°–60°."""
    s = (times - times[0]) / max(times[-1] - times[0], 1e-9)
    azimuth = rng.uniform(0, 2 * np.pi) + 2 * np.pi * turns * s
    elevation = np.radians(40 + 18 * np.sin(2 * np.pi * 1.5 * s + rng.uniform(0, 2 * np.pi)))
    radii = radius * (1 + 0.08 * np.sin(2 * np.pi * 2 * s + rng.uniform(0, 2 * np.pi)))
    X = np.stack(
        [
            look_at(_spherical(centre, X_WTab, r, a, e), centre, WORLD_UP)
            for r, a, e in zip(radii, azimuth, elevation, strict=True)
        ]
    )
    return _shake(rng, X, fps, translation=0.001, rotation=np.radians(0.12))


def arkit_error(
    rng: np.random.Generator, times: np.ndarray, drift_m: float = 0.004, drift_rad: float = np.radians(0.25)
) -> np.ndarray:
    """World-frame pose error D(t) (N, 4, 4) of visual-inertial odometry: a slow drift from I.

    Written poses are D(t) · X_WC(t): a random walk that reaches about drift_m and drift_rad
    by the end of the capture.
    """
    n = len(times)
    walk = np.cumsum(band_limited_noise(rng, n, 6, sigma_frames=10.0), axis=0)
    walk -= walk[0]
    end = np.maximum(np.abs(walk).max(axis=0), 1e-9)
    walk = walk / end  # each component within [-1, 1], zero at the start
    D = np.tile(np.eye(4), (n, 1, 1))
    D[:, :3, 3] = walk[:, 3:] * drift_m / np.sqrt(3)
    D[:, :3, :3] = Rotation.from_rotvec(walk[:, :3] * drift_rad / np.sqrt(3)).as_matrix()
    return D
