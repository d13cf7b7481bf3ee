"""TSDF fusion of masked RGB-D frames with open3d's tensor VoxelBlockGrid; mesh clean-up."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh

from spot_pipeline.camera import view_slopes
from spot_pipeline.geometry import invert


def clean_edges(
    depth: np.ndarray, confidence: np.ndarray, K: np.ndarray, min_confidence: int, max_view_angle_deg: float
) -> np.ndarray:
    """Depth without low-confidence pixels and without pixels beside a depth step (flying pixels).

    A step is steeper than a surface seen at `max_view_angle_deg` from its ray would make: how large
    that is grows with the depth, so a table a metre away seen obliquely is kept and a pixel
    straddling a mug's outline at 30 cm is not.
    """
    steepest, _ = view_slopes(depth, K)
    keep = (depth > 0) & (confidence >= min_confidence) & (steepest <= np.tan(np.radians(max_view_angle_deg)))
    return np.where(keep, depth, 0.0).astype(np.float32)


def new_volume(voxel_size: float) -> o3d.t.geometry.VoxelBlockGrid:
    """An empty TSDF volume with colour."""
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel_size,
        block_resolution=8,
        block_count=20000,
    )


def integrate(
    volume: o3d.t.geometry.VoxelBlockGrid,
    depth: np.ndarray,
    rgb: np.ndarray,
    K: np.ndarray,
    X_VC: np.ndarray,
    depth_max: float,
    trunc_voxels: float,
) -> None:
    """Fuse one frame (depth in metres, 0 = skip) seen from X_VC (camera in the volume's frame)."""
    if not np.any((depth > 0) & (depth < depth_max)):
        return  # nothing of the object in view
    depth_image = o3d.t.geometry.Image(np.ascontiguousarray(depth[:, :, None], dtype=np.float32))
    color_image = o3d.t.geometry.Image(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
    # Open3d truncates a voxel's projected pixel coordinates to integers: with pixel centres at
    # integers that reads the pixel half a pixel up and left, and every oblique surface fuses
    # that much off (a table seen at 40 degrees a millimetre low, a plate's floor under it).
    # Half a pixel on the principal point makes the truncation a rounding.
    intrinsic = o3c.Tensor(K + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]), o3c.float64)
    extrinsic = o3c.Tensor(invert(X_VC), o3c.float64)
    try:
        blocks = volume.compute_unique_block_coordinates(
            depth_image, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels
        )
    except RuntimeError as exc:
        # open3d samples the depth sparsely to find blocks; a frame with only a few object
        # pixels can touch none, and open3d raises rather than returning nothing.
        if "No block is touched" in str(exc):
            return
        raise
    volume.integrate(blocks, depth_image, color_image, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels)


def extract_mesh(volume: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> trimesh.Trimesh:
    """The zero level set as a trimesh mesh with vertex colours (uint8)."""
    mesh = volume.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
    vertices = np.asarray(mesh.vertices)
    colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8)
    return trimesh.Trimesh(vertices, np.asarray(mesh.triangles), vertex_colors=colors, process=True)


def main_components(mesh: trimesh.Trimesh, min_fraction: float = 0.01) -> trimesh.Trimesh:
    """Drop the specks: keep components with at least min_fraction of the largest one's faces
    (a thin stem or handle the depth cannot resolve may split one object into parts)."""
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    largest = max(len(p.faces) for p in parts)
    return trimesh.util.concatenate([p for p in parts if len(p.faces) >= min_fraction * largest])


def decimate(mesh: trimesh.Trimesh, max_triangles: int) -> trimesh.Trimesh:
    """Quadric decimation to a triangle budget (open3d), keeping vertex colours."""
    if max_triangles <= 0 or len(mesh.faces) <= max_triangles:
        return mesh
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces)
    )
    legacy.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0)
    simple = legacy.simplify_quadric_decimation(max_triangles)
    colors = (np.clip(np.asarray(simple.vertex_colors), 0, 1) * 255).astype(np.uint8)
    return trimesh.Trimesh(np.asarray(simple.vertices), np.asarray(simple.triangles), vertex_colors=colors)
