"""Accuracy metrics against ground truth: Chamfer distance between surfaces, mask IoU."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree


def chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = 20000) -> tuple[float, float, float]:
    """Symmetric mean Chamfer distance in metres, with its accuracy (a → b) and completeness (b → a)."""
    pa = trimesh.sample.sample_surface(a, samples, seed=1)[0]
    pb = trimesh.sample.sample_surface(b, samples, seed=2)[0]
    accuracy = float(cKDTree(pb).query(pa)[0].mean())
    completeness = float(cKDTree(pa).query(pb)[0].mean())
    return (accuracy + completeness) / 2, accuracy, completeness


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
