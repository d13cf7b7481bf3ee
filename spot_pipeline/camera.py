"""Pinhole intrinsics with pixel centres at integer coordinates; projection and back-projection."""

from __future__ import annotations

import numpy as np


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3×3 camera matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """K for the same camera resampled from (W, H) to (W', H').

    With pixel centres at integers, pixel u covers [u - ½, u + ½], so u' + ½ = s·(u + ½).
    """
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def project(K: np.ndarray, points_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of camera-frame points (N, 3)."""
    points_C = np.asarray(points_C, dtype=np.float64)
    z = points_C[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (points_C[:, :2] / z[:, None]) * np.diag(K)[:2] + K[:2, 2]
    return uv, z


def backproject(K: np.ndarray, depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (N, 3) of the valid (depth > 0, and in mask) pixels of a depth map."""
    depth = np.asarray(depth, dtype=np.float64)
    valid = depth > 0 if mask is None else (depth > 0) & mask
    v, u = np.nonzero(valid)
    z = depth[v, u]
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def parse_size(text: str) -> tuple[int, int]:
    """(W, H) from "WIDTHxHEIGHT"; ValueError when it is not two positive integers."""
    w, h = (int(v) for v in text.lower().split("x"))
    if w <= 0 or h <= 0:
        raise ValueError(text)
    return w, h


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world pose X_WC (OpenCV axes) at `eye` looking at `target`, image-up along `up`."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)  # OpenCV y points down: x = y × z with y ≈ −up
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    X = np.eye(4)
    X[:3, :3] = np.stack([x, y, z], axis=1)
    X[:3, 3] = eye
    return X
