"""What the tracker knows about an object and a frame: the mesh's renderer and size, the observed points."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from spot_pipeline.camera import EDGE_ON_DEG, facing
from spot_pipeline.render import MeshRenderer, crop_intrinsics, pixel_rays, square_box


@dataclass
class Observation:
    """One RGB-D frame at the working resolution, with its depth lifted to camera-frame points."""

    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    K: np.ndarray  # (3, 3)
    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    mask: np.ndarray | None = None  # (H, W) bool: the object's 2-D mask, when one is known
    occluder: np.ndarray | None = None  # (H, W) float32 rendered z-depth of the other tracked objects

    def __post_init__(self) -> None:
        h, w = self.depth.shape
        self.size = (w, h)
        self.points_C = (pixel_rays(self.K, self.size) * self.depth[..., None]).astype(
            np.float32
        )  # (H, W, 3)
        self.valid = self.depth > 0

    @cached_property
    def surface_depth(self) -> np.ndarray:
        """(H, W) the depth where it measures a surface: 0 on the ramps a phone smooths over outlines."""
        return np.where(facing(self.depth, self.K, EDGE_ON_DEG), self.depth, 0.0)

    def behind_others(self, points_C: np.ndarray) -> np.ndarray:
        """(M,) bool: which camera-frame points (M, 3) another tracked object, rendered nearer, hides."""
        if self.occluder is None:
            return np.zeros(len(points_C), bool)
        w, h = self.size
        z = np.maximum(points_C[:, 2], 1e-6)
        u = np.clip(np.rint(points_C[:, 0] / z * self.K[0, 0] + self.K[0, 2]), 0, w - 1).astype(np.int64)
        v = np.clip(np.rint(points_C[:, 1] / z * self.K[1, 1] + self.K[1, 2]), 0, h - 1).astype(np.int64)
        return hidden_by(self.occluder[v, u], points_C[:, 2])


@dataclass
class Axis:
    """A line in the mesh frame: the near-symmetry axis an object is turned about."""

    direction: np.ndarray  # (3,) unit
    point: np.ndarray  # (3,) a point on it


def _mismatch(tree: cKDTree, points: np.ndarray, direction: np.ndarray, point: np.ndarray) -> float:
    turns = Rotation.from_rotvec(np.outer(np.radians([60, 120, 180]), direction)).as_matrix()
    return float(np.mean([tree.query((points - point) @ R.T + point)[0].mean() for R in turns]))


KNOWN_OCCLUSION_M = 0.005  # a tracked object rendered this far in front of a model point hides it


def hidden_by(occluder_depth: np.ndarray, model_depth: np.ndarray) -> np.ndarray:
    """Where another object's rendered depth lies in front of the model's (same shapes; 0 = none)."""
    return (occluder_depth > 0) & (occluder_depth < model_depth - KNOWN_OCCLUSION_M)


def nearest_depth(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per pixel the nearer of two rendered depth maps (H, W), 0 meaning nothing there."""
    return np.where((a == 0) | ((b > 0) & (b < a)), b, a)


class TrackedObject:
    """A mesh ready for render-and-compare: its renderer, centre, radius and surface samples."""

    def __init__(
        self, name: str, mesh: trimesh.Trimesh, samples: int = 2000, symmetric_z: bool = False
    ) -> None:
        self.name = name
        self.mesh = mesh
        # Declared a solid of revolution about its z axis (manifest `symmetry: z`): a turn about that
        # axis changes nothing, so none is ever tried.
        self.symmetric_z = symmetric_z
        self.renderer = MeshRenderer(mesh)
        lo, hi = mesh.bounds
        self.centre_O = (lo + hi) / 2
        self.radius = float(np.linalg.norm(hi - lo) / 2)
        self.corners_O = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        points, faces = trimesh.sample.sample_surface_even(mesh, samples, seed=0)
        self.samples_O = np.asarray(points)  # (S, 3) for ADD, ICP and the baselines
        self.sample_normals_O = np.asarray(mesh.face_normals[faces])

    @cached_property
    def diameter(self) -> float:
        """Largest distance between two surface samples (the ADD-S success scale)."""
        hull = trimesh.convex.convex_hull(self.samples_O).vertices
        return float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=-1)))

    @cached_property
    def spin_axis(self) -> Axis:
        """The axis (mesh frame) about which the surface looks most alike when turned: the axis of a body
        of revolution, even with a handle or a spout on it.

        Directions tried: the principal axes and the mesh frame's own axes (a handle tilts the principal
        axes; modellers usually align the frame). The line is then moved off the centroid, which a handle
        pulls aside, to where the turned surface matches best.
        """
        points = self.samples_O[:: max(len(self.samples_O) // 500, 1)]
        centroid = points.mean(axis=0)
        _, vectors = np.linalg.eigh(np.cov((points - centroid).T))
        tree = cKDTree(points)
        directions = np.concatenate([vectors.T, np.eye(3)])
        direction = min(directions, key=lambda d: _mismatch(tree, points, d, centroid))
        u = np.cross(direction, [1.0, 0, 0] if abs(direction[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        w = np.cross(direction, u)
        point = centroid
        for step in (0.08 * self.radius, 0.02 * self.radius):
            grid = [point + a * step * u + b * step * w for a in range(-2, 3) for b in range(-2, 3)]
            point = min(grid, key=lambda p: _mismatch(tree, points, direction, p))
        return Axis(direction, point)

    @cached_property
    def surface_tree(self) -> tuple[np.ndarray, cKDTree]:
        """About a thousand of the surface samples (P, 3) and their KD-tree, for shape comparisons."""
        points = self.samples_O[:: max(len(self.samples_O) // 1000, 1)]
        return points, cKDTree(points)

    @cached_property
    def flips_O(self) -> np.ndarray:
        """Half turns (3, 4, 4) about the principal axes through the surface's centroid: a box, a plate
        or a can turned this way looks almost the same, and a registration may land on the wrong one."""
        centroid = self.samples_O.mean(axis=0)
        _, axes = np.linalg.eigh(np.cov((self.samples_O - centroid).T))
        out = np.tile(np.eye(4), (3, 1, 1))
        for k, axis in enumerate(axes.T):
            out[k, :3, :3] = 2 * np.outer(axis, axis) - np.eye(3)  # 180° about `axis`
            out[k, :3, 3] = centroid - out[k, :3, :3] @ centroid
        return out

    def box(
        self, K: np.ndarray, X_CO: np.ndarray, pad: float = 0.1
    ) -> tuple[float, float, float, float] | None:
        """Image region (x0, y0, x1, y1) that the posed object can cover, padded; None behind the camera."""
        corners_C = self.corners_O @ X_CO[:3, :3].T + X_CO[:3, 3]
        if np.any(corners_C[:, 2] <= 0.02):
            return None
        uv = corners_C[:, :2] / corners_C[:, 2:] * np.diag(K)[:2] + K[:2, 2]
        (x0, y0), (x1, y1) = uv.min(axis=0), uv.max(axis=0)
        px, py = pad * (x1 - x0) + 1, pad * (y1 - y0) + 1
        return x0 - px, y0 - py, x1 + px, y1 + py

    def in_view(self, K: np.ndarray, X_CO: np.ndarray, size: tuple[int, int]) -> bool:
        """Whether the object's centre, posed at X_CO, is in front of the camera and inside the image."""
        centre = X_CO[:3, :3] @ self.centre_O + X_CO[:3, 3]
        if centre[2] <= 0.05:
            return False
        u, v = centre[:2] / centre[2] * np.diag(K)[:2] + K[:2, 2]
        return 0 <= u < size[0] and 0 <= v < size[1]

    def render_crop(
        self, K: np.ndarray, X_CO: np.ndarray, cells: int, normals: bool = False, colours: bool = False
    ):
        """Render at X_CO in a square crop of cells × cells around the object; (rendering, K_crop)."""
        box = self.box(K, X_CO)
        if box is None:
            return None, None
        K_crop = crop_intrinsics(K, square_box(box), (cells, cells))
        return self.renderer.render(K_crop, X_CO[None], (cells, cells), normals, colours), K_crop

    def render_in_image(self, K: np.ndarray, X_CO: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Z-depth (H, W) of the posed object in the full image, rays cast only inside its box."""
        w, h = size
        depth = np.zeros((h, w), np.float32)
        box = self.box(K, X_CO, pad=0.02)
        if box is None:
            return depth
        x0, y0 = max(int(np.floor(box[0])), 0), max(int(np.floor(box[1])), 0)
        x1, y1 = min(int(np.ceil(box[2])) + 1, w), min(int(np.ceil(box[3])) + 1, h)
        if x1 <= x0 or y1 <= y0:
            return depth
        K_crop = np.array(K, np.float64)
        K_crop[0, 2] -= x0
        K_crop[1, 2] -= y0
        depth[y0:y1, x0:x1] = self.renderer.render(K_crop, X_CO[None], (x1 - x0, y1 - y0)).depth[0]
        return depth

    def visible_points(self, K: np.ndarray, X_CO: np.ndarray, cells: int = 40) -> VisiblePoints:
        """Surface points, normals and colours (mesh frame) seen by a camera at X_CO, from a coarse render;
        points on the silhouette carry the outward direction of the outline in the image."""
        rendering, K_crop = self.render_crop(K, X_CO, cells, normals=True, colours=True)
        if rendering is None:
            return VisiblePoints(
                np.zeros((0, 3)), np.zeros((0, 3)), None, np.zeros(0, bool), np.zeros((0, 2))
            )
        mask = rendering.mask[0]
        v, u = np.nonzero(mask)
        z = rendering.depth[0][v, u].astype(np.float64)
        x, y = (u - K_crop[0, 2]) / K_crop[0, 0] * z, (v - K_crop[1, 2]) / K_crop[1, 1] * z
        points_O = (np.stack([x, y, z], -1) - X_CO[:3, 3]) @ X_CO[:3, :3]
        colours = None if rendering.colour is None else rendering.colour[0][v, u]
        filled = mask.astype(np.uint8)
        edge = (filled - cv2.erode(filled, np.ones((3, 3), np.uint8), borderValue=0)).astype(bool)[v, u]
        smooth = cv2.GaussianBlur(filled.astype(np.float32), (5, 5), 1.0)
        outward = -np.stack([cv2.Sobel(smooth, cv2.CV_32F, 1, 0), cv2.Sobel(smooth, cv2.CV_32F, 0, 1)], -1)[
            v, u
        ]
        length = np.linalg.norm(outward, axis=1, keepdims=True)
        edge &= length[:, 0] > 1e-3
        outward = np.where(length > 1e-3, outward / np.maximum(length, 1e-6), 0.0)
        return VisiblePoints(points_O, rendering.normal_O[0][v, u].astype(np.float64), colours, edge, outward)


@dataclass
class VisiblePoints:
    """What one view of the mesh shows: points (M, 3), normals (M, 3), colours (M, 3) in [0, 1] or None."""

    points_O: np.ndarray
    normals_O: np.ndarray
    colours: np.ndarray | None
    edge: np.ndarray  # (M,) bool: on the silhouette
    outward: np.ndarray  # (M, 2) unit image direction out of the silhouette (0 inside)

    def subset(self, keep: np.ndarray) -> VisiblePoints:
        """The points at indices `keep`."""
        colours = None if self.colours is None else self.colours[keep]
        return VisiblePoints(
            self.points_O[keep], self.normals_O[keep], colours, self.edge[keep], self.outward[keep]
        )
