"""CPU rendering of one mesh (open3d raycasting): z-depth, mask, normals and colours, batched over poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


@dataclass
class Rendering:
    """Renders of one mesh at B poses, each (H, W)."""

    depth: np.ndarray  # (B, H, W) float32 z-depth, 0 where the mesh is not seen
    normal_O: np.ndarray | None = None  # (B, H, W, 3) float32 face normals in the mesh frame
    colour: np.ndarray | None = None  # (B, H, W, 3) float32 in [0, 1], from the vertex colours

    @property
    def mask(self) -> np.ndarray:
        """(B, H, W) bool: where the mesh is seen."""
        return self.depth > 0


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera-frame ray directions (H, W, 3) with z = 1 through every pixel centre."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def crop_intrinsics(
    K: np.ndarray, box: tuple[float, float, float, float], size: tuple[int, int]
) -> np.ndarray:
    """K of a crop covering the image region box = (x0, y0, x1, y1) (pixel edges), resampled to size."""
    x0, y0, x1, y1 = box
    sx, sy = size[0] / (x1 - x0), size[1] / (y1 - y0)
    out = np.array(K, dtype=np.float64)
    out[0, 0], out[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    out[0, 2] = (K[0, 2] - x0 + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] - y0 + 0.5) * sy - 0.5
    return out


def square_box(box, scale: float = 1.0) -> tuple[float, float, float, float]:
    """The square around a box's centre with the box's larger side times scale."""
    x0, y0, x1, y1 = box
    side = max(x1 - x0, y1 - y0) * scale
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """An open3d raycasting scene of one triangle mesh (vertices (V, 3), faces (F, 3))."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
    )
    return scene


class MeshRenderer:
    """A mesh in its own frame O, built into a raycasting scene once and rendered at many poses."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.scene = raycasting_scene(mesh.vertices, mesh.faces)
        self.faces = np.asarray(mesh.faces, np.int64)
        colours = getattr(mesh.visual, "vertex_colors", None)
        kind = getattr(mesh.visual, "kind", None)
        self.vertex_colours = (
            np.asarray(colours, np.float32)[:, :3] / 255.0
            if kind == "vertex" and colours is not None
            else None
        )

    @property
    def has_colour(self) -> bool:
        """Whether the mesh carries per-vertex colours."""
        return self.vertex_colours is not None

    def depth(self, K: np.ndarray, X_CO: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Z-depth (H, W) float32 of the mesh posed at X_CO, 0 where it is not seen."""
        return self.render(K, X_CO[None], size).depth[0]

    def render(
        self,
        K: np.ndarray,
        X_CO: np.ndarray,
        size: tuple[int, int],
        normals: bool = False,
        colours: bool = False,
    ) -> Rendering:
        """Render at poses X_CO (B, 4, 4) through K (3, 3) or per pose (B, 3, 3), all in one ray cast."""
        X_CO = np.asarray(X_CO, np.float64).reshape(-1, 4, 4)
        B = len(X_CO)
        Ks = np.broadcast_to(np.asarray(K, np.float64), (B, 3, 3))
        if np.allclose(Ks, Ks[0]):
            dirs_C = pixel_rays(Ks[0], size).reshape(1, -1, 3)  # (1, H·W, 3), shared by every pose
        else:
            dirs_C = np.stack([pixel_rays(k, size) for k in Ks]).reshape(B, -1, 3)
        R_CO, t_CO = X_CO[:, :3, :3], X_CO[:, :3, 3]
        # A ray d_C in the camera is R_OC · d_C in the mesh frame (row vectors: d_C · R_CO).
        dirs_O = np.matmul(dirs_C, R_CO)  # (B, H·W, 3); matmul, as einsum is many times slower here
        origin_O = -np.matmul(R_CO.transpose(0, 2, 1), t_CO[..., None])[..., 0]  # −R_COᵀ t_CO
        rays = np.empty((B, size[1] * size[0], 6), np.float32)
        rays[..., :3] = origin_O[:, None, :]
        rays[..., 3:] = dirs_O
        rays = rays.reshape(B, size[1], size[0], 6)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = hits["t_hit"].numpy()
        seen = np.isfinite(t_hit)
        out = Rendering(np.where(seen, t_hit, 0.0).astype(np.float32))  # rays have camera z = 1
        if normals:
            out.normal_O = np.where(seen[..., None], hits["primitive_normals"].numpy(), 0.0)
        if colours and self.vertex_colours is not None:
            ids = hits["primitive_ids"].numpy()
            face = np.where(seen, ids, 0).astype(np.int64)
            uv = hits["primitive_uvs"].numpy()
            corners = self.vertex_colours[self.faces[face]]  # (B, H, W, 3 corners, 3)
            weights = np.stack([1 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)
            blended = np.matmul(weights[..., None, :], corners)[..., 0, :]
            out.colour = np.where(seen[..., None], blended, 0.0)
        return out
