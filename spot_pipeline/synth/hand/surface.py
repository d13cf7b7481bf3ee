"""Signed distance to the held object, interpolated in a lattice filled in as the search asks."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from spot_pipeline.render import raycasting_scene

FAR = 0.025  # beyond this from the surface the distance lattice keeps only a bound


class Surface:
    """Signed distance to a watertight mesh, positive outside (open3d's raycasting scene).

    The search asks for many points close together, so by default distances are interpolated in a
    lattice whose nodes are computed when first needed; `exact` asks the mesh itself.
    """

    def __init__(self, mesh: trimesh.Trimesh | None, pitch: float = 0.004) -> None:
        self.scene = None
        if mesh is None:
            return
        self.scene = raycasting_scene(mesh.vertices, mesh.faces)
        # No point of the surface is farther than this from a vertex: a cheap bound on distance.
        self.vertices = cKDTree(mesh.vertices)
        self.vertex_gap = 0.58 * float(mesh.edges_unique_length.max())
        # The lattice covers what a hand in H can reach round the grasp point.
        self.pitch = pitch
        self.origin = np.array([-0.12, -0.2, -0.2])
        self.nodes = np.full(
            np.ceil((np.array([0.22, 0.2, 0.2]) - self.origin) / pitch).astype(int) + 1, np.nan
        )

    def exact(self, points: np.ndarray) -> np.ndarray:
        """Signed distance at points (..., 3) from the mesh; +inf everywhere when there is no mesh."""
        points = np.asarray(points, np.float64)
        if self.scene is None:
            return np.full(points.shape[:-1], np.inf)
        flat = o3d.core.Tensor(points.reshape(-1, 3).astype(np.float32))
        # The sign comes from counting crossings along a ray; three rays outvote one that grazes an edge.
        distance = self.scene.compute_signed_distance(flat, nsamples=3).numpy()
        return distance.astype(np.float64).reshape(points.shape[:-1])

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Signed distance at points (..., 3), trilinear in the lattice (exact outside it)."""
        points = np.asarray(points, np.float64)
        if self.scene is None:
            return np.full(points.shape[:-1], np.inf)
        flat = points.reshape(-1, 3)
        u = (flat - self.origin) / self.pitch
        shape = np.array(self.nodes.shape)
        inside = np.all((u >= 0) & (u < shape - 1), axis=1)
        out = np.empty(len(flat))
        if not inside.all():
            out[~inside] = self.exact(flat[~inside])
            u = u[inside]
        cell = u.astype(np.int64)
        f = u - cell
        strides = np.array([shape[1] * shape[2], shape[2], 1])
        corners = (cell @ strides)[:, None] + _CORNERS @ strides  # (N, 8) flat node indices
        nodes = self.nodes.reshape(-1)
        values = nodes[corners]
        missing = np.isnan(values)
        if missing.any():
            todo = np.unique(corners[missing])
            ijk = np.stack(np.unravel_index(todo, self.nodes.shape), axis=1)
            nodes[todo] = self._node_values(self.origin + ijk * self.pitch)
            values = nodes[corners]
        wx, wy, wz = (np.stack([1.0 - f[:, i], f[:, i]], axis=1) for i in range(3))
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)
        out[inside] = np.einsum("ij,ij->i", w, values)
        return out.reshape(points.shape[:-1])

    def _node_values(self, points: np.ndarray) -> np.ndarray:
        """Exact distances near the surface; far from it only ±FAR, which is all the search needs."""
        reach = FAR + self.vertex_gap  # no vertex this near: the surface is at least FAR away
        near = self.vertices.query(points, distance_upper_bound=reach)[0] < reach
        out = np.empty(len(points))
        out[near] = self.exact(points[near])
        if not near.all():
            far = o3d.core.Tensor(points[~near].astype(np.float32))
            occupied = self.scene.compute_occupancy(far, nsamples=3).numpy()
            out[~near] = np.where(occupied > 0.5, -FAR, FAR)
        return out


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
