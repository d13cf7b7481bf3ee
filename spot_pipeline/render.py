"""CPU rendering of one mesh: z-depth images at any pose and pinhole camera (open3d raycasting)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh


class MeshRenderer:
    """A mesh in its own frame O, built into a raycasting scene once and rendered at many poses."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
        )

    def depth(self, K: np.ndarray, X_CO: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Z-depth (H, W) float32 of the mesh posed at X_CO, 0 where it is not seen."""
        w, h = size
        # open3d wants the extrinsic (scene → camera), which is X_CO for a scene in frame O.
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(X_CO), w, h
        )
        t_hit = self.scene.cast_rays(rays)["t_hit"].numpy()
        return np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)  # rays have camera z = 1
