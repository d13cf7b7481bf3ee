"""One pass over a scan: mask each frame, fuse the object's depth, carve free space; a closed mesh."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from spot_pipeline import progress
from spot_pipeline.camera import EDGE_ON_DEG, backproject, facing
from spot_pipeline.capture import Capture
from spot_pipeline.geometry import invert, make_pose, transform_points
from spot_pipeline.reconstruct.carve import FreeSpace, marching_cubes, paint, solid_sdf
from spot_pipeline.reconstruct.fuse import clean_edges, extract_mesh, integrate, main_components, new_volume
from spot_pipeline.reconstruct.isolate import ObjectRegion, footprint_raster, in_raster, region_mask


@dataclass
class FusionConfig:
    """How frames are cleaned, masked and fused."""

    voxel: float = 0.0015
    trunc_voxels: float = 2.5
    depth_max: float = 2.0
    weight_threshold: float = 2.0
    cut_height: float = 0.002
    margin: float = 0.01  # around the footprint, for masks and for the solid
    min_confidence: int = 1  # for fusion
    carve_min_confidence: int = 1
    max_view_angle_deg: float = EDGE_ON_DEG  # depth steps steeper than a surface seen this edge-on are edges


@dataclass
class Fused:
    """The solid mesh and the coloured fused surface (table frame), and each frame's object points."""

    mesh: trimesh.Trimesh
    surface: trimesh.Trimesh
    points_Tab: list[np.ndarray] | None  # per frame, its masked points (M, 3); when asked for


def fuse_object(
    capture: Capture,
    region: ObjectRegion,
    X_WC: np.ndarray,
    config: FusionConfig,
    keep_points: bool = False,
    label: str = "fuse",
    use: np.ndarray | None = None,
) -> Fused:
    """Stream the capture once with camera poses X_WC (N, 4, 4): the object's closed, coloured mesh.

    `use` (N,) bool leaves out frames without a pose (kept as empty point sets).
    """
    voxel = config.voxel
    raster = footprint_raster(region, config.margin)
    X_TabW = invert(region.X_WTab)
    X_VTab = lattice_frame(voxel)
    X_VW = X_VTab @ X_TabW
    low = np.r_[region.footprint.min(0) - config.margin, -2 * voxel] + X_VTab[:3, 3]
    high = np.r_[region.footprint.max(0) + config.margin, region.height + config.margin] + X_VTab[:3, 3]
    volume = new_volume(voxel)
    space = FreeSpace(low, high, voxel, config.trunc_voxels * voxel)
    points = [] if keep_points else None
    frames = progress.track(capture.frames(), total=len(capture), unit="frames", description=label)
    for frame in frames:
        if use is not None and not use[frame.index]:
            if points is not None:
                points.append(np.zeros((0, 3)))
            continue
        X_TabC = X_TabW @ X_WC[frame.index]
        X_VC = X_VW @ X_WC[frame.index]
        object_depth = _object_depth(frame, region, X_WC[frame.index], config, raster)
        integrate(volume, object_depth, frame.rgb, frame.K, X_VC, config.depth_max, config.trunc_voxels)
        # Carving trusts more pixels than fusion does: the ones beside the silhouette carve the
        # space next to the object, and a flying pixel there only carves inside the TSDF's band.
        # Nor do they trust a ramp smoothed over an edge: its far side would carve into the object.
        carving = (
            (frame.confidence >= config.carve_min_confidence)
            & (frame.depth < config.depth_max)
            & facing(frame.depth, frame.K, config.max_view_angle_deg)
        )
        space.add(np.where(carving, frame.depth, 0.0), frame.K, X_VC)
        if points is not None:
            points.append(transform_points(X_TabC, backproject(frame.K, object_depth)))
    grid_xy = space.centres.reshape(*space.shape, 3)[:, :, 0]
    footprint = in_raster(grid_xy.reshape(-1, 3), raster).reshape(space.shape[:2])
    sdf = solid_sdf(
        volume, space, config.weight_threshold, config.cut_height, footprint, table_offset=voxel / 2
    )
    X_TabV = invert(X_VTab)
    surface = extract_mesh(volume, config.weight_threshold).apply_transform(X_TabV)
    mesh = main_components(marching_cubes(sdf, space.start, voxel)) if np.any(sdf < 0) else trimesh.Trimesh()
    mesh.apply_transform(X_TabV)
    return Fused(paint(mesh, surface) if len(mesh.faces) else mesh, surface, points)


def lattice_frame(voxel: float) -> np.ndarray:
    """X_VTab: the table frame in the voxel grid's, whose layers straddle the table plane."""
    # Open3d's voxel centres lie at multiples of the voxel; shifted half a voxel, layers lie half
    # a voxel under and over the plane, and a thin part lying on the table (a plate's floor, a
    # few millimetres up) has a voxel centre inside it. With a layer on the plane itself the
    # first layer above sits a whole voxel up, and a part thinner than that vanishes.
    return make_pose(t=[0.0, 0.0, -voxel / 2])


def masked_points(
    capture: Capture, region: ObjectRegion, X_WC: np.ndarray, config: FusionConfig, frames: np.ndarray
) -> dict[int, np.ndarray]:
    """The chosen frames' masked depth points (M, 3) in the table frame, by frame index."""
    raster = footprint_raster(region, config.margin)
    X_TabW = invert(region.X_WTab)
    out = {}
    for i in frames:
        frame = capture.frame(int(i))
        object_depth = _object_depth(frame, region, X_WC[i], config, raster)
        out[int(i)] = transform_points(X_TabW @ X_WC[i], backproject(frame.K, object_depth))
    return out


def _object_depth(frame, region: ObjectRegion, X_WC: np.ndarray, config: FusionConfig, raster) -> np.ndarray:
    """The frame's clean depth inside the object's prism (with the table under and right round it)."""
    depth = clean_edges(
        frame.depth, frame.confidence, frame.K, config.min_confidence, config.max_view_angle_deg
    )
    mask = region_mask(region, depth, frame.K, X_WC, config.margin, min_height=-config.margin, raster=raster)
    return np.where(mask, depth, 0.0)
