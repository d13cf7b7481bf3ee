"""The two baselines: KLT point tracking lifted to 3-D with a RANSAC rigid fit (SPOT's comparison), and
plain ICP of the whole mesh against the observed depth (no rendering, no occlusion reasoning)."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from spot_pipeline.geometry import invert
from spot_pipeline.tracking.model import Observation, TrackedObject
from spot_pipeline.tracking.score import confidence
from spot_pipeline.tracking.tracker import LOST, REINIT, TRACKED, TrackStep


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def _step(obj: TrackedObject, obs: Observation, X_WC: np.ndarray, X_CO: np.ndarray, ok: bool, was_ok: bool):
    fit, visible, rendered = confidence(obs, obj, X_CO)
    status = (TRACKED if was_ok else REINIT) if ok else LOST
    return TrackStep(X_CO, X_WC @ X_CO, fit if visible > 0 else 0.0, status, rendered)


class PointTracker:
    """Pyramidal KLT on points of the object's mask, lifted with depth; X_CO by RANSAC + Kabsch per frame."""

    def __init__(
        self, obj: TrackedObject, X_WO: np.ndarray, max_points: int = 150, min_points: int = 8
    ) -> None:
        self.obj, self.X_WO = obj, np.array(X_WO, np.float64)
        self.max_points, self.min_points = max_points, min_points
        self.gray: np.ndarray | None = None
        self.uv = np.zeros((0, 1, 2), np.float32)
        self.points_O = np.zeros((0, 3))
        self.ok = True

    def _seed(self, obs: Observation, gray: np.ndarray, X_CO: np.ndarray) -> None:
        """New points on the object's rendered mask, their object-frame positions from the current pose."""
        rendered = self.obj.render_in_image(obs.K, X_CO, obs.size)
        mask = ((rendered > 0) & obs.valid).astype(np.uint8) * 255
        corners = cv2.goodFeaturesToTrack(gray, self.max_points, 0.01, 3, mask=mask)
        if corners is None:
            self.uv, self.points_O = np.zeros((0, 1, 2), np.float32), np.zeros((0, 3))
            return
        px = np.rint(corners[:, 0]).astype(int)
        points_C = obs.points_C[px[:, 1], px[:, 0]].astype(np.float64)
        self.uv, self.points_O = corners.astype(np.float32), (points_C - X_CO[:3, 3]) @ X_CO[:3, :3]

    def step(self, obs: Observation, X_WC: np.ndarray, redetect=None) -> TrackStep:
        """Track the points into this frame and fit the object's pose to them."""
        gray = cv2.cvtColor(obs.rgb, cv2.COLOR_RGB2GRAY)
        X_CO = invert(X_WC) @ self.X_WO
        was_ok = self.ok
        if self.gray is None:
            self._seed(obs, gray, X_CO)
            self.gray = gray
            return _step(self.obj, obs, X_WC, X_CO, True, True)
        if len(self.uv):
            uv, status, _ = cv2.calcOpticalFlowPyrLK(
                self.gray, gray, self.uv, None, winSize=(15, 15), maxLevel=3
            )
            back, status_b, _ = cv2.calcOpticalFlowPyrLK(
                gray, self.gray, uv, None, winSize=(15, 15), maxLevel=3
            )
            good = (
                (status[:, 0] == 1)
                & (status_b[:, 0] == 1)
                & (np.linalg.norm(back - self.uv, axis=2)[:, 0] < 1.0)
            )
            self.uv, self.points_O = uv[good], self.points_O[good]
        self.gray = gray
        w, h = obs.size
        px = np.rint(self.uv[:, 0]).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        px = np.clip(px, 0, [w - 1, h - 1])
        lifted = inside & obs.valid[px[:, 1], px[:, 0]]
        self.ok = False
        if lifted.sum() >= self.min_points:
            source, target = (
                self.points_O[lifted],
                obs.points_C[px[lifted, 1], px[lifted, 0]].astype(np.float64),
            )
            pairs = np.stack([np.arange(len(source))] * 2, axis=1)
            result = o3d.pipelines.registration.registration_ransac_based_on_correspondence(
                _cloud(source),
                _cloud(target),
                o3d.utility.Vector2iVector(pairs),
                0.01,
                o3d.pipelines.registration.TransformationEstimationPointToPoint(),
                3,
                [],
                o3d.pipelines.registration.RANSACConvergenceCriteria(200, 0.999),
            )
            if len(result.correspondence_set) >= self.min_points:
                X_CO, self.ok = np.asarray(result.transformation), True
        self.X_WO = X_WC @ X_CO
        if len(self.uv) < self.max_points // 3:
            self._seed(obs, gray, X_CO)  # top up from the current estimate (its error is kept)
        return _step(self.obj, obs, X_WC, X_CO, self.ok, was_ok)


class IcpTracker:
    """Point-to-plane ICP of the mesh's surface samples against the observed points near the last pose."""

    def __init__(self, obj: TrackedObject, X_WO: np.ndarray, max_distance_m: float = 0.02) -> None:
        self.obj, self.X_WO, self.max_distance = obj, np.array(X_WO, np.float64), max_distance_m
        self.source = _cloud(obj.samples_O)
        self.ok = True

    def step(self, obs: Observation, X_WC: np.ndarray, redetect=None) -> TrackStep:
        """Align the mesh to the observed points around where it was in the last frame."""
        X_CO = invert(X_WC) @ self.X_WO
        centre = X_CO[:3, :3] @ self.obj.centre_O + X_CO[:3, 3]
        points = obs.points_C[obs.valid].astype(np.float64)
        near = points[np.linalg.norm(points - centre, axis=1) < 1.3 * self.obj.radius]
        was_ok, self.ok = self.ok, False
        if len(near) >= 30:
            target = _cloud(near)
            target.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
            result = o3d.pipelines.registration.registration_icp(
                self.source,
                target,
                self.max_distance,
                X_CO,
                o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=20),
            )
            if result.fitness > 0.05:
                X_CO, self.ok = np.asarray(result.transformation), True
        self.X_WO = X_WC @ X_CO
        return _step(self.obj, obs, X_WC, X_CO, self.ok, was_ok)
