"""TSDF fusion of masked RGB-D frames with open3d's tensor VoxelBlockGrid, then a watertight mesh."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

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
    if not np.any((depth > 0) & (depth < depth_max)):
        return  # nothing of the object in view
    depth_image = o3d.t.geometry.Image(np.ascontiguousarray(depth[:, :, None], dtype=np.float32))
    color_image = o3d.t.geometry.Image(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
    intrinsic = o3c.Tensor(K, o3c.float64)
    extrinsic = o3c.Tensor(invert(X_WC), o3c.float64)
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


def solid_mesh(surface_Tab: trimesh.Trimesh, pitch: float, cut_height: float) -> trimesh.Trimesh:
    """A watertight mesh of the solid the fused surface encloses, closed flat on the table (z = 0).

    The surface above `cut_height` (below it object and table blur) is voxelised and closed
    (small gaps), its lowest ring is extruded down to the table, the enclosed volume is filled,
    and the boundary of that solid is meshed by marching cubes on its signed distance. A hole the
    scan never saw stays open as a cavity, but the result is always a closed surface.
    """
    count = int(min(max(surface_Tab.area / (0.5 * pitch) ** 2, 1e4), 3e6))
    points, _ = trimesh.sample.sample_surface(surface_Tab, count, seed=0)
    points = points[points[:, 2] > cut_height]
    # Voxel centres at origin + index · pitch; z is placed so that a face between layers is z = 0.
    origin = np.floor(points.min(axis=0) / pitch) * pitch - 3 * pitch
    origin[2] = -2.5 * pitch
    index = np.floor((points - origin) / pitch + 0.5).astype(int)
    dims = index.max(axis=0) + 4
    surface = np.zeros(dims, bool)
    surface[tuple(index.T)] = True
    surface = ndimage.binary_closing(surface, ndimage.generate_binary_structure(3, 1), border_value=0)
    table, cut = 3, int(np.ceil((cut_height - origin[2]) / pitch))
    footprint = ndimage.binary_fill_holes(surface[:, :, cut : cut + 2].any(axis=2))
    surface[:, :, table : cut + 1] |= footprint[:, :, None]
    solid = ndimage.binary_fill_holes(surface)
    sdf = (
        np.where(
            solid,
            -(ndimage.distance_transform_edt(solid) - 0.5),
            ndimage.distance_transform_edt(~solid) - 0.5,
        )
        * pitch
    )
    mesh = _marching_cubes(sdf, pitch)
    mesh.vertices += origin
    _, nearest = cKDTree(surface_Tab.vertices).query(mesh.vertices)
    mesh.visual.vertex_colors = np.asarray(surface_Tab.visual.vertex_colors)[nearest]
    return mesh


def _marching_cubes(sdf: np.ndarray, pitch: float) -> trimesh.Trimesh:
    """Zero level set of a dense SDF (metres, grid index · pitch) through open3d's VoxelBlockGrid."""
    block = 8
    volume = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=pitch,
        block_resolution=block,
        block_count=int(np.prod(np.ceil(np.array(sdf.shape) / block) + 1)),
    )
    blocks = np.stack(
        np.meshgrid(*[np.arange(int(np.ceil(n / block))) for n in sdf.shape], indexing="ij"), axis=-1
    ).reshape(-1, 3)
    volume.hashmap().activate(o3c.Tensor(blocks.astype(np.int32)))
    coords, flat = volume.voxel_coordinates_and_flattened_indices()
    ijk = np.round(coords.numpy() / pitch).astype(int)
    inside = np.all(ijk < np.array(sdf.shape), axis=1)
    values = np.full(len(ijk), 1.0, np.float32)  # beyond the grid: outside
    values[inside] = np.clip(sdf[tuple(ijk[inside].T)] / (3 * pitch), -1, 1)
    tsdf = volume.attribute("tsdf").reshape((-1,))
    weight = volume.attribute("weight").reshape((-1,))
    order = flat.numpy().astype(np.int64)
    tsdf_values = np.zeros(tsdf.shape[0], np.float32)
    tsdf_values[order] = values
    tsdf[:] = o3c.Tensor(tsdf_values)
    weights = np.zeros(weight.shape[0], np.float32)
    weights[order] = 1.0
    weight[:] = o3c.Tensor(weights)
    legacy = volume.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
    return trimesh.Trimesh(np.asarray(legacy.vertices), np.asarray(legacy.triangles), process=True)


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
    mesh = main_components(mesh)
    mesh.vertices = transform_points(X_TabW, mesh.vertices)
    return mesh
