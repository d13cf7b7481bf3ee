"""SE(3) toolkit: 4×4 float64 poses in Drake monogram notation (X_AB maps B to A coordinates)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# ARKit/OpenGL camera axes (x right, y up, z backward) ↔ OpenCV axes (x right, y down, z forward).
# The flip is its own inverse, so the same matrix converts both ways.
X_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def make_pose(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4×4 pose from a 3×3 rotation and a translation (identity where omitted)."""
    X = np.eye(4)
    if R is not None:
        X[:3, :3] = R
    if t is not None:
        X[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return X


def invert(X: np.ndarray) -> np.ndarray:
    """Inverse of one pose (4, 4) or a batch (N, 4, 4), using R^T rather than a general inverse."""
    X = np.asarray(X, dtype=np.float64)
    R = X[..., :3, :3]
    t = X[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(X)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*poses: np.ndarray) -> np.ndarray:
    """Product X_1 · X_2 · … (broadcasts over leading batch dimensions)."""
    out = np.asarray(poses[0], dtype=np.float64)
    for X in poses[1:]:
        out = out @ np.asarray(X, dtype=np.float64)
    return out


def transform_points(X: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply pose X (4, 4) to points (N, 3)."""
    points = np.asarray(points, dtype=np.float64)
    return points @ X[:3, :3].T + X[:3, 3]


def pose_from_quat(q_xyzw: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Pose(s) from scalar-last quaternions (…, 4) and translations (…, 3)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = q.shape[:-1]
    X = np.tile(np.eye(4), (*batch, 1, 1))
    X[..., :3, :3] = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*batch, 3, 3)
    X[..., :3, 3] = t
    return X


def pose_to_quat(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scalar-last quaternion (…, 4) with qw ≥ 0 and translation (…, 3) of pose(s)."""
    X = np.asarray(X, dtype=np.float64)
    batch = X.shape[:-2]
    q = Rotation.from_matrix(X[..., :3, :3].reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)  # one hemisphere, so stored values are unique
    return q.reshape(*batch, 4), X[..., :3, 3].copy()


def rotation_to_6d(R: np.ndarray) -> np.ndarray:
    """Continuous 6D representation: the first two columns of R, (…, 3, 3) → (…, 6)."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rotation_from_6d(d6: np.ndarray) -> np.ndarray:
    """Rotation matrices from 6D vectors by Gram–Schmidt, (…, 6) → (…, 3, 3)."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def rotation_distance(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between rotations (…, 3, 3), in [0, π]."""
    R_rel = np.swapaxes(np.asarray(R_a), -1, -2) @ np.asarray(R_b)
    cos = (np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def translation_distance(X_a: np.ndarray, X_b: np.ndarray) -> np.ndarray:
    """Euclidean distance between the translations of poses (…, 4, 4)."""
    return np.linalg.norm(np.asarray(X_a)[..., :3, 3] - np.asarray(X_b)[..., :3, 3], axis=-1)


def interpolate(X_a: np.ndarray, X_b: np.ndarray, alpha: float | np.ndarray) -> np.ndarray:
    """Poses between X_a (α=0) and X_b (α=1): slerp on rotation, linear on translation."""
    alphas = np.atleast_1d(np.asarray(alpha, dtype=np.float64))
    rotations = Rotation.from_matrix(np.stack([X_a[:3, :3], X_b[:3, :3]]))
    R = Slerp([0.0, 1.0], rotations)(alphas).as_matrix()
    t = (1.0 - alphas)[:, None] * X_a[:3, 3] + alphas[:, None] * X_b[:3, 3]
    out = np.tile(np.eye(4), (len(alphas), 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return out[0] if np.ndim(alpha) == 0 else out


def interpolate_trajectory(times: np.ndarray, poses: np.ndarray, query_times: np.ndarray) -> np.ndarray:
    """Resample poses (N, 4, 4) known at increasing times (N,) at query_times (M,), clamped."""
    times = np.asarray(times, dtype=np.float64)
    query = np.clip(np.asarray(query_times, dtype=np.float64), times[0], times[-1])
    R = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))(query).as_matrix()
    t = np.stack([np.interp(query, times, poses[:, :3, 3][:, i]) for i in range(3)], axis=-1)
    out = np.tile(np.eye(4), (len(query), 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return out


def camera_gl_to_cv(X_WC_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world pose with ARKit/OpenGL camera axes → the same camera with OpenCV axes."""
    return np.asarray(X_WC_gl, dtype=np.float64) @ X_GL_CV


def camera_cv_to_gl(X_WC_cv: np.ndarray) -> np.ndarray:
    """Camera-to-world pose with OpenCV camera axes → ARKit/OpenGL camera axes."""
    return np.asarray(X_WC_cv, dtype=np.float64) @ X_GL_CV


def is_rigid(X: np.ndarray, atol: float = 1e-6) -> bool:
    """True when X is a proper rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    X = np.asarray(X)
    R = X[:3, :3]
    return bool(
        X.shape == (4, 4)
        and np.allclose(R.T @ R, np.eye(3), atol=atol)
        and np.isclose(np.linalg.det(R), 1.0, atol=atol)
        and np.allclose(X[3], [0, 0, 0, 1], atol=atol)
    )
