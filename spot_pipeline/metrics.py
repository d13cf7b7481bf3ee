"""Accuracy metrics against ground truth: Chamfer distance, mask IoU, ADD, ADD-S and their AUC."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from spot_pipeline.render import raycasting_scene


def chamfer(
    a: trimesh.Trimesh,
    b: trimesh.Trimesh,
    samples: int = 20000,
    b_seen: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[float, float, float]:
    """Symmetric mean Chamfer distance in metres, with its accuracy (a → b) and completeness (b → a).

    Points sampled on each surface are measured to the other surface itself, not to its samples: the
    distance between two sample sets has a floor set by their spacing (a 40 cm oven against itself
    scores 3.4 mm with 20,000 samples), which would hide the errors of large objects. `b_seen` maps
    b's samples (N, 3) to (N,) bool: completeness only over the part of b a sensor saw."""
    pa = trimesh.sample.sample_surface(a, samples, seed=1)[0]
    pb = trimesh.sample.sample_surface(b, samples, seed=2)[0]
    if b_seen is not None:
        pb = pb[b_seen(pb)]
    accuracy = float(_distance_to_surface(b, pa).mean())
    completeness = float(_distance_to_surface(a, pb).mean())
    return (accuracy + completeness) / 2, accuracy, completeness


def seen_from(
    mesh: trimesh.Trimesh,
    K: np.ndarray,
    size: tuple[int, int],
    X_MC: np.ndarray,
    tolerance: float = 0.002,
) -> Callable[[np.ndarray], np.ndarray]:
    """A test of which points on the mesh some camera X_MC (N, 4, 4) with intrinsics K and image
    size (W, H) sees unoccluded by the mesh: (P, 3) points in the mesh frame → (P,) bool."""
    scene = raycasting_scene(mesh.vertices, mesh.faces)

    def test(points: np.ndarray) -> np.ndarray:
        seen = np.zeros(len(points), bool)
        for X in X_MC:
            p_C = (points - X[:3, 3]) @ X[:3, :3]  # (P, 3) in the camera
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * p_C[:, 0] / p_C[:, 2] + K[0, 2]
                v = K[1, 1] * p_C[:, 1] / p_C[:, 2] + K[1, 2]
            ahead = (p_C[:, 2] > 0) & (u >= -0.5) & (u < size[0] - 0.5) & (v >= -0.5) & (v < size[1] - 0.5)
            ray = points[ahead] - X[:3, 3]
            distance = np.linalg.norm(ray, axis=1)
            rays = np.hstack([np.broadcast_to(X[:3, 3], ray.shape), ray / distance[:, None]])
            hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
            seen[np.flatnonzero(ahead)[hit > distance - tolerance]] = True
        return seen

    return test


def _distance_to_surface(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) from each point to the nearest point of the mesh's triangles."""
    scene = raycasting_scene(mesh.vertices, mesh.faces)
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def rigid_fit(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """The rigid X (4, 4) with X · a ≈ b for points (N, 3) (Kabsch), and the mean residual."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, cb - R @ ca
    return X, float(np.linalg.norm(a @ R.T + X[:3, 3] - b, axis=1).mean())


def add(X_est: np.ndarray, X_true: np.ndarray, points_O: np.ndarray) -> np.ndarray:
    """ADD (m): mean distance between model points (M, 3) under estimated and true poses, per pose (N,)."""
    X_est, X_true = np.asarray(X_est).reshape(-1, 4, 4), np.asarray(X_true).reshape(-1, 4, 4)
    a = np.einsum("nij,mj->nmi", X_est[:, :3, :3], points_O) + X_est[:, None, :3, 3]
    b = np.einsum("nij,mj->nmi", X_true[:, :3, :3], points_O) + X_true[:, None, :3, 3]
    return np.linalg.norm(a - b, axis=-1).mean(axis=1)


def add_s(X_est: np.ndarray, X_true: np.ndarray, points_O: np.ndarray) -> np.ndarray:
    """ADD-S (m): mean distance from each truly placed model point to the closest estimated one, per pose."""
    X_est, X_true = np.asarray(X_est).reshape(-1, 4, 4), np.asarray(X_true).reshape(-1, 4, 4)
    out = np.empty(len(X_est))
    for i, (E, T) in enumerate(zip(X_est, X_true, strict=True)):
        estimated = points_O @ E[:3, :3].T + E[:3, 3]
        out[i] = cKDTree(estimated).query(points_O @ T[:3, :3].T + T[:3, 3])[0].mean()
    return out


def auc(errors: np.ndarray, max_threshold: float = 0.1) -> float:
    """Area under the accuracy–threshold curve from 0 to max_threshold, in percent (YCB-Video's AUC)."""
    errors = np.sort(np.asarray(errors, np.float64))
    if len(errors) == 0:
        return 0.0
    thresholds = np.linspace(0.0, max_threshold, 1001)
    accuracy = np.searchsorted(errors, thresholds, side="right") / len(errors)
    return float(np.trapezoid(accuracy, thresholds) / max_threshold * 100.0)
