"""One RGB-D frame as a table and the things standing on it: plane by RANSAC, clusters above it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from spot_pipeline.camera import backproject
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, transform_points
from spot_pipeline.reconstruct.isolate import plane_towards, table_frame


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """x0, y0, x1, y1 (inclusive) of a non-empty boolean mask's pixels."""
    v, u = np.nonzero(mask)
    return int(u.min()), int(v.min()), int(u.max()), int(v.max())


@dataclass
class Cluster:
    """Points standing on the table that belong together, and the pixels they came from."""

    label: int
    points_Tab: np.ndarray  # (M, 3)
    uv: np.ndarray  # (M, 2) int pixel of each point
    pixels: np.ndarray  # (H, W) bool
    hue_sat: np.ndarray  # (M, 2) uint8 HSV hue and saturation of the pixels
    distance: float  # median depth of its pixels, metres
    X_CTab: np.ndarray  # the table frame in the camera that saw it
    K: np.ndarray
    size: tuple[int, int]  # (W, H) of the frame

    def joined(self, other: Cluster) -> Cluster:
        """The two clusters as one."""
        n, m = len(self.points_Tab), len(other.points_Tab)
        return Cluster(
            self.label,
            np.concatenate([self.points_Tab, other.points_Tab]),
            np.concatenate([self.uv, other.uv]),
            self.pixels | other.pixels,
            np.concatenate([self.hue_sat, other.hue_sat]),
            (self.distance * n + other.distance * m) / (n + m),
            self.X_CTab,
            self.K,
            self.size,
        )

    @property
    def eye_Tab(self) -> np.ndarray:
        """The camera centre in the table frame."""
        return invert(self.X_CTab)[:3, 3]

    @property
    def tolerance(self) -> float:
        """How far a depth point may lie off a surface and still be on it: LiDAR noise grows
        with distance (about 2 mm at 0.4 m, twice that at 0.8 m)."""
        return 0.005 + 0.01 * self.distance**2

    @property
    def box(self) -> tuple[int, int, int, int]:
        """x0, y0, x1, y1 (inclusive) of its pixels."""
        return mask_box(self.pixels)


@dataclass
class TableScene:
    """A frame's table (X_CTab: table frame in the camera, z up) and the clusters on it."""

    X_CTab: np.ndarray
    clusters: list[Cluster]
    depth: np.ndarray  # (H, W) metres
    rgb: np.ndarray  # (H, W, 3) uint8
    K: np.ndarray


def table_scene(
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    where,
    max_depth: float = 2.0,
    plane_threshold: float = 0.006,
    min_height: float = 0.006,
    cluster_eps: float = 0.012,
    min_points: int = 60,
) -> TableScene:
    """Find the table plane in one frame and cluster what stands on it (DBSCAN on 4 mm voxels)."""
    valid = (depth > 0) & (depth < max_depth)
    v, u = np.nonzero(valid)
    points_C = backproject(K, depth, valid)
    if len(points_C) < 500:
        raise InputError(where, "frame 0 has too few depth pixels to find the table")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_C)).voxel_down_sample(0.005)
    plane = plane_towards(cloud, plane_threshold, np.zeros(3))
    X_CTab = table_frame(plane, np.median(points_C, axis=0), np.zeros((1, 3)))
    points_Tab = transform_points(invert(X_CTab), points_C)
    above = (points_Tab[:, 2] > min_height) & (points_Tab[:, 2] < 0.6)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    clusters = []
    if above.sum() >= min_points:
        p = points_Tab[above]
        sparse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(0.004)
        centres = np.asarray(sparse.points)
        labels = np.asarray(sparse.cluster_dbscan(cluster_eps, min_points=4))
        # Every pixel takes the label of its nearest voxel centre.
        _, nearest = cKDTree(centres).query(p)
        pixel_labels = labels[nearest]
        uu, vv = u[above], v[above]
        for label in np.unique(labels[labels >= 0]):
            member = pixel_labels == label
            if member.sum() < min_points:
                continue
            pixels = np.zeros(depth.shape, bool)
            pixels[vv[member], uu[member]] = True
            uv = np.c_[uu[member], vv[member]]
            hue_sat = hsv[vv[member], uu[member], :2]
            distance = float(np.median(depth[vv[member], uu[member]]))
            size = (depth.shape[1], depth.shape[0])
            clusters.append(Cluster(int(label), p[member], uv, pixels, hue_sat, distance, X_CTab, K, size))
    return TableScene(X_CTab, clusters, depth, rgb, K)
