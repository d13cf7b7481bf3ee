"""TSDF fusion of masked RGB-D frames with open3d's tensor VoxelBlockGrid, then a watertight mesh."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh

from spot_pipeline.geometry import invert, transform_points


def clean_edges(
    depth: np.ndarray, confidence: np.ndarray, min_confidence: int, max_jump: float
) -> np.ndarray:
    """Depth without low-confidence pixels and without pixels beside a depth step (flying pixels)."""
    padded = np.pad(depth, 1, mode="edge")
    jump = np.zeros_like(depth)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        neighbour = padded[dy : dy + depth.shape[0], dx : dx + depth.shape[1]]
        jump = np.maximum(jump, np.where(neighbour > 0, np.abs(neighbour - depth), max_jump + 1))
    keep = (depth > 0) & (confidence >= min_confidence) & (jump <= max_jump)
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
    X_WC: np.ndarray,
    depth_max: float,
    trunc_voxels: float,
) -> None:
    """Fuse one frame (depth in metres, 0 = skip) seen from X_WC into the volume."""
    depth_image = o3d.t.geometry.Image(np.ascontiguousarray(depth[:, :, None], dtype=np.float32))
    color_image = o3d.t.geometry.Image(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
    intrinsic = o3c.Tensor(K, o3c.float64)
    extrinsic = o3c.Tensor(invert(X_WC), o3c.float64)
    blocks = volume.compute_unique_block_coordinates(
        depth_image, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels
    )
    volume.integrate(blocks, depth_image, color_image, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels)


def extract_mesh(volume: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float) -> trimesh.Trimesh:
    """The zero level set as a trimesh mesh with vertex colours (uint8)."""
    mesh = volume.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
    vertices = np.asarray(mesh.vertices)
    colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8)
    return trimesh.Trimesh(vertices, np.asarray(mesh.triangles), vertex_colors=colors, process=True)


def largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Keep the connected component with the most faces."""
    parts = mesh.split(only_watertight=False)
    return max(parts, key=lambda m: len(m.faces)) if len(parts) > 1 else mesh


def close_on_table(mesh_Tab: trimesh.Trimesh, cut_height: float) -> trimesh.Trimesh:
    """Cut the mesh just above the table (where table and object blur) and close it flat at z = 0.

    The cut cap is triangulated by trimesh; its vertices are then lowered onto the table plane,
    so the side walls run down to the table and the bottom is flat.
    """
    colors = mesh_Tab.visual.vertex_colors
    sliced = mesh_Tab.slice_plane([0, 0, cut_height], [0, 0, 1], cap=True)
    vertices = sliced.vertices.copy()
    on_cap = np.abs(vertices[:, 2] - cut_height) < 1e-6
    vertices[on_cap, 2] = 0.0
    # Colours: nearest original vertex (the slice adds vertices on the cut).
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(mesh_Tab.vertices).query(sliced.vertices)
    return trimesh.Trimesh(vertices, sliced.faces, vertex_colors=np.asarray(colors)[nearest], process=True)


def repair(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Merge duplicates, drop degenerate faces, fix winding and fill small holes."""
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(mesh)
    trimesh.repair.fill_holes(mesh)
    return mesh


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


def fuse_frames(
    frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    voxel_size: float,
    depth_max: float,
    trunc_voxels: float,
    weight_threshold: float,
    X_TabW: np.ndarray,
) -> trimesh.Trimesh:
    """Fuse (depth, rgb, K, X_WC) frames; the largest surface component, in the table frame."""
    volume = new_volume(voxel_size)
    for depth, rgb, K, X_WC in frames:
        integrate(volume, depth, rgb, K, X_WC, depth_max, trunc_voxels)
    mesh = extract_mesh(volume, weight_threshold)
    if len(mesh.faces) == 0:
        return mesh
    mesh = largest_component(mesh)
    mesh.vertices = transform_points(X_TabW, mesh.vertices)
    return mesh
