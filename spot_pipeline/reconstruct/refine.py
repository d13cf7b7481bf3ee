"""Camera pose refinement against the fused model: regularised point-to-plane Gauss–Newton.

Odometry drifts by millimetres and fractions of a degree, slowly. Each frame's correction is a
small rigid motion about the object's centre, solved against the model with a Huber weight per
point and a Tikhonov prior that keeps it small (a cylinder alone cannot fix its own spin); the
corrections are then smoothed over time, as drift is, and anchored so the first frame stays put.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert, make_pose, rotation_distance


def _solve_correction(
    points: np.ndarray,
    tree: cKDTree,
    model_points: np.ndarray,
    normals: np.ndarray,
    centre: np.ndarray,
    max_distance: float,
    noise: float,
    prior_rad: float,
    prior_m: float,
    iterations: int = 8,
) -> np.ndarray:
    """Twist (ω, v) (6,) about `centre` that best moves points onto the model surface."""
    twist = np.zeros(6)
    prior = np.diag([1 / prior_rad**2] * 3 + [1 / prior_m**2] * 3)
    for _ in range(iterations):
        R = Rotation.from_rotvec(twist[:3]).as_matrix()
        moved = (points - centre) @ R.T + centre + twist[3:]
        distance, index = tree.query(moved, distance_upper_bound=max_distance)
        ok = np.isfinite(distance)
        if ok.sum() < 50:
            break
        p, q, n = moved[ok], model_points[index[ok]], normals[index[ok]]
        residual = np.einsum("ij,ij->i", n, p - q)
        weight = np.minimum(1.0, 1.5 * noise / np.maximum(np.abs(residual), 1e-12))  # Huber
        J = np.c_[np.cross(p - centre, n), n]
        H = (J * weight[:, None]).T @ J / noise**2 + prior
        g = (J * weight[:, None]).T @ residual / noise**2 + prior @ twist
        step = -np.linalg.solve(H, g)
        twist += step
        if np.linalg.norm(step[:3]) < 1e-5 and np.linalg.norm(step[3:]) < 1e-5:
            break
    return twist


def refine_poses(
    model_W: trimesh.Trimesh,
    frame_points_W: list[np.ndarray],
    X_WC: np.ndarray,
    max_distance: float,
    noise: float = 0.002,
    prior_deg: float = 0.5,
    prior_m: float = 0.005,
    smooth_frames: float = 3.0,
    anchor: int = 0,
) -> tuple[np.ndarray, dict]:
    """Corrected camera poses (N, 4, 4) and a report of how far they moved."""
    samples, face = trimesh.sample.sample_surface_even(model_W, 40000, seed=0)
    normals = model_W.face_normals[face]
    tree = cKDTree(samples)
    centre = model_W.bounds.mean(axis=0)
    twists = np.zeros((len(X_WC), 6))
    for i, points in enumerate(frame_points_W):
        if len(points) >= 100:
            twists[i] = _solve_correction(
                points, tree, samples, normals, centre, max_distance, noise, np.radians(prior_deg), prior_m
            )
    if smooth_frames > 0:
        twists = gaussian_filter1d(twists, smooth_frames, axis=0, mode="nearest")
    about_centre = make_pose(t=centre)
    corrections = np.stack(
        [
            about_centre @ make_pose(Rotation.from_rotvec(t[:3]).as_matrix(), t[3:]) @ invert(about_centre)
            for t in twists
        ]
    )
    corrections = invert(corrections[anchor]) @ corrections
    refined = corrections @ X_WC
    moved = np.linalg.norm(refined[:, :3, 3] - X_WC[:, :3, 3], axis=1)
    turned = np.degrees(rotation_distance(refined[:, :3, :3], X_WC[:, :3, :3]))
    report = {
        "mean_mm": round(float(moved.mean() * 1000), 2),
        "max_mm": round(float(moved.max() * 1000), 2),
        "mean_deg": round(float(turned.mean()), 3),
        "max_deg": round(float(turned.max()), 3),
    }
    return refined, report
