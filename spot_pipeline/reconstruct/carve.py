"""A watertight solid from the fused TSDF and the free space every frame's rays carve.

The TSDF places the surface precisely where the object was seen. Elsewhere (the bottom on the
table, the deep inside of a vase, the far side of a thin part) a voxel is outside only if some
frames looked through it: their measured depth lies behind it. What no ray passed through stays
solid, so the result is closed by construction, with no hole filling that an open container
(a mug, a vase) would defeat.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from spot_pipeline.geometry import invert


class FreeSpace:
    """Per voxel of a box in the table frame, how many frames saw through it and how many saw it."""

    def __init__(self, low: np.ndarray, high: np.ndarray, pitch: float, tolerance: float):
        # The lattice is open3d's: voxel centres at integer multiples of the pitch.
        self.pitch = pitch
        self.tolerance = tolerance
        self.start = np.floor(np.asarray(low) / pitch).astype(int) - 1
        self.shape = tuple(int(n) for n in np.ceil(np.asarray(high) / pitch).astype(int) + 2 - self.start)
        axes = [(self.start[i] + np.arange(self.shape[i])) * pitch for i in range(3)]
        self.centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
        self.carved = np.zeros(len(self.centres), np.uint16)  # frames whose ray passed through
        self.seen = np.zeros(len(self.centres), np.uint16)  # frames with a depth behind or at it

    def add(self, depth: np.ndarray, K: np.ndarray, X_TabC: np.ndarray) -> None:
        """Count one frame's votes (depth in metres, 0 = unknown; camera pose in the table frame)."""
        X_CTab = invert(X_TabC).astype(np.float32)
        p = self.centres @ X_CTab[:3, :3].T + X_CTab[:3, 3]  # (N, 3) in the camera
        z = p[:, 2]
        ahead = z > 0.05
        index = np.nonzero(ahead)[0]
        u = np.round(K[0, 0] * p[index, 0] / z[index] + K[0, 2]).astype(np.int64)
        v = np.round(K[1, 1] * p[index, 1] / z[index] + K[1, 2]).astype(np.int64)
        h, w = depth.shape
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        index, u, v = index[inside], u[inside], v[inside]
        measured = depth[v, u]
        known = measured > 0
        index, measured = index[known], measured[known]
        self.seen[index] += 1
        self.carved[index[z[index] < measured - self.tolerance]] += 1

    def is_free(self, min_votes: int, min_fraction: float) -> np.ndarray:
        """(X, Y, Z) bool: carved by at least min_votes frames and that fraction of those that saw it."""
        free = (self.carved >= min_votes) & (self.carved >= min_fraction * self.seen)
        return free.reshape(self.shape)


def solid_sdf(
    volume: o3d.t.geometry.VoxelBlockGrid,
    space: FreeSpace,
    weight_threshold: float,
    cut_height: float,
    footprint: np.ndarray,
    min_votes: int = 2,
    min_fraction: float = 0.1,
    table_offset: float = 0.0,
) -> np.ndarray:
    """Signed distance (metres, negative inside) on the free-space grid.

    The fused TSDF where it is observed, +truncation where rays carved the space free. A voxel
    neither seen nor carved (inside the object, or in a corner no ray reached, such as the deep
    middle of a vase) takes the side of the nearest voxel that is known. Below `cut_height` the
    object blurs into the table, so the layer nearest it is extruded down to the table. `footprint` (X, Y)
    bool marks where the object may stand. `table_offset` is the table-frame height of the
    lattice's z = 0 layer (the grid lies in a frame shifted along the table normal).
    """
    trunc = space.tolerance
    sdf = np.where(space.is_free(min_votes, min_fraction), trunc, np.nan).astype(np.float32)
    coords, flat = volume.voxel_coordinates_and_flattened_indices()
    flat = flat.numpy().astype(np.int64)
    tsdf = volume.attribute("tsdf").reshape((-1,)).numpy()[flat]
    weight = volume.attribute("weight").reshape((-1,)).numpy()[flat]
    ijk = np.round(coords.numpy() / space.pitch).astype(int) - space.start
    ok = (weight >= weight_threshold) & np.all((ijk >= 0) & (ijk < np.array(space.shape)), axis=1)
    sdf[tuple(ijk[ok].T)] = tsdf[ok] * trunc
    unknown = np.isnan(sdf)
    if unknown.all():
        return np.full(space.shape, trunc, np.float32)
    to_air = ndimage.distance_transform_edt(~(sdf > 0))
    to_solid = ndimage.distance_transform_edt(~(sdf <= 0)) if np.any(sdf <= 0) else np.inf
    sdf[unknown] = np.where((to_solid <= to_air)[unknown], -trunc, trunc)
    # What encloses no free space yet reads positive is a bubble of noise inside the object.
    solid = ndimage.binary_fill_holes(sdf < 0)
    sdf[solid & (sdf >= 0)] = -0.5 * space.pitch
    z = (space.start[2] + np.arange(space.shape[2])) * space.pitch + table_offset
    # The layer nearest the cut: on a lattice straddling the table the one below it may lie within
    # the table's depth noise (the footprint grows), the one above it over a thin part's top.
    cut = int(np.argmin(np.where(z > 0, np.abs(z - cut_height), np.inf)))
    if cut > 0:
        sdf[:, :, :cut] = sdf[:, :, cut : cut + 1]
    _table_below(sdf, z)
    sdf[~footprint] = np.maximum(sdf[~footprint], trunc)
    return sdf


def _table_below(sdf: np.ndarray, z: np.ndarray) -> None:
    """Nothing below the table plane z = 0; the solid's base crosses zero on the plane itself."""
    np.maximum(sdf, -z[None, None, :], out=sdf)
    above = int(np.searchsorted(z, 0.0, side="left"))  # the first layer at or above the table
    if 0 < above < len(z):
        # The layer under the plane mirrors the one over it: marching cubes puts the zero
        # crossing halfway between them, on the plane when the lattice straddles it evenly.
        over = sdf[:, :, above]
        sdf[:, :, above - 1] = np.where(over < 0, -over, sdf[:, :, above - 1])


def marching_cubes(sdf: np.ndarray, start: np.ndarray, pitch: float) -> trimesh.Trimesh:
    """Closed zero level set of a dense SDF (metres) whose voxel (0, 0, 0) sits at start · pitch."""
    block = 8
    padded = np.pad(sdf, 1, constant_values=pitch)  # outside beyond the grid: the surface closes
    volume = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=pitch,
        block_resolution=block,
        block_count=int(np.prod(np.ceil(np.array(padded.shape) / block) + 1)),
    )
    blocks = np.stack(
        np.meshgrid(*[np.arange(int(np.ceil(n / block))) for n in padded.shape], indexing="ij"), axis=-1
    ).reshape(-1, 3)
    volume.hashmap().activate(o3c.Tensor(blocks.astype(np.int32)))
    coords, flat = volume.voxel_coordinates_and_flattened_indices()
    ijk = np.round(coords.numpy() / pitch).astype(int)
    inside = np.all(ijk < np.array(padded.shape), axis=1)
    values = np.ones(len(ijk), np.float32)
    values[inside] = np.clip(padded[tuple(ijk[inside].T)] / (3 * pitch), -1, 1)
    order = flat.numpy().astype(np.int64)
    capacity = volume.attribute("tsdf").reshape((-1,)).shape[0]
    tsdf, weights = np.zeros(capacity, np.float32), np.zeros(capacity, np.float32)
    tsdf[order], weights[order] = values, 1.0
    volume.attribute("tsdf").reshape((-1,))[:] = o3c.Tensor(tsdf)
    volume.attribute("weight").reshape((-1,))[:] = o3c.Tensor(weights)
    legacy = volume.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
    mesh = trimesh.Trimesh(np.asarray(legacy.vertices), np.asarray(legacy.triangles), process=True)
    mesh.vertices += (np.asarray(start) - 1) * pitch
    return mesh


def paint(mesh: trimesh.Trimesh, surface: trimesh.Trimesh) -> trimesh.Trimesh:
    """Vertex colours from the nearest vertex of the coloured fused surface."""
    if len(surface.vertices):
        _, nearest = cKDTree(surface.vertices).query(mesh.vertices)
        mesh.visual.vertex_colors = np.asarray(surface.visual.vertex_colors)[nearest]
    return mesh
