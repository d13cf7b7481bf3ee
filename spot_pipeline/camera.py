"""Pinhole intrinsics with pixel centres at integer coordinates; projection, back-projection, and the
slopes a depth map implies."""

from __future__ import annotations

import numpy as np

# A depth map's slope more edge-on than this, against the pixel's ray, is no surface measured: it is a
# phone's smoothing across an object's outline, from the near depth to the far one.
EDGE_ON_DEG = 80.0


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


def facing(depth: np.ndarray, K: np.ndarray, max_view_angle_deg: float) -> np.ndarray:
    """(H, W) bool: pixels whose surface, from the depth gradient, is seen within the angle of its ray.

    A phone's depth map is smoothed over edges: across an object's outline it ramps from the near
    depth to the far one, and the pixels on the ramp are points in mid-air beside the object or
    inside it. A ramp reads as a surface seen edge-on, which no well-measured surface is. Unlike
    `clean_edges` this keeps the pixel right beside a clean step: its own surface faces the camera.
    """
    _, surface = view_slopes(depth, K)
    return (depth > 0) & (surface <= np.tan(np.radians(max_view_angle_deg)))


def view_slopes(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the tangent of the view angle its depth steps imply: the steepest step to any of
    its four neighbours (inf beside a hole), and the surface's, from the gentler side on each axis."""
    z = np.asarray(depth, dtype=np.float32)
    padded = np.pad(z, 1, mode="edge")  # beyond the image: no step
    h, w = z.shape
    steepest = np.zeros_like(z)
    surface_squared = np.zeros_like(z)
    for axis, focal in ((1, K[0, 0]), (0, K[1, 1])):
        sides = []
        for step in (-1, 1):
            dy, dx = (1 + step, 1) if axis == 0 else (1, 1 + step)
            neighbour = padded[dy : dy + h, dx : dx + w]
            # A depth step over one pixel, against the pixel's width on a surface facing the ray.
            tangent = np.abs(neighbour - z) * np.float32(focal) / np.maximum(z, np.float32(1e-6))
            sides.append(np.where(neighbour > 0, tangent, np.inf))
        steepest = np.maximum(steepest, np.maximum(*sides))
        gentler = np.minimum(*sides)
        surface_squared += np.where(np.isfinite(gentler), gentler, 0.0) ** 2  # no neighbour: no slope
    return steepest, np.sqrt(surface_squared)
