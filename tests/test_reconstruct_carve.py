"""The solid from fusion and carving: thin parts on the table, edge pixels, what a scan can see."""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from spot_pipeline.camera import facing, look_at
from spot_pipeline.geometry import invert
from spot_pipeline.metrics import chamfer, seen_from
from spot_pipeline.reconstruct.carve import FreeSpace, marching_cubes, solid_sdf
from spot_pipeline.reconstruct.fuse import clean_edges, integrate, new_volume
from spot_pipeline.reconstruct.scan import lattice_frame

VOXEL = 0.0025
K = np.array([[200.0, 0, 128], [0, 200.0, 96], [0, 0, 1]])


def _depth_of_disc(X_TabC: np.ndarray, radius: float, thickness: float) -> np.ndarray:
    """Depth (192, 256) of the table plane z = 0 with a flat disc of the given thickness on it."""
    v, u = np.mgrid[0:192, 0:256]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)
    R, t = X_TabC[:3, :3], X_TabC[:3, 3]
    d = rays @ R.T  # ray directions in the table frame, per unit of camera depth
    depth = np.zeros((192, 256))
    for height, inside in ((thickness, True), (0.0, False)):
        z = (height - t[2]) / d[..., 2]
        hit = t + z[..., None] * d
        on_disc = np.hypot(hit[..., 0], hit[..., 1]) < radius
        take = (depth == 0) & (z > 0) & (on_disc if inside else True)
        depth[take] = z[take]
    return depth.astype(np.float32)


def test_a_disc_thinner_than_a_voxel_on_the_table_is_kept():
    radius, thickness = 0.05, 0.002  # 2 mm: less than one voxel (2.5 mm) above the table
    X_VTab = lattice_frame(VOXEL)
    low = np.array([-0.06, -0.06, -2 * VOXEL]) + X_VTab[:3, 3]
    high = np.array([0.06, 0.06, 0.02]) + X_VTab[:3, 3]
    volume = new_volume(VOXEL)
    space = FreeSpace(low, high, VOXEL, 2.5 * VOXEL)
    for azimuth in np.radians(np.arange(0, 360, 30)):
        eye = 0.35 * np.array([np.cos(azimuth) * 0.6, np.sin(azimuth) * 0.6, 0.8])
        X_TabC = look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))
        depth = _depth_of_disc(X_TabC, radius, thickness)
        depth[np.hypot(*np.meshgrid(np.arange(256) - 128, np.arange(192) - 96)) > 90] = 0  # the table far off
        rgb = np.full((192, 256, 3), 128, np.uint8)
        integrate(volume, depth, rgb, K, X_VTab @ X_TabC, 2.0, 2.5)
        space.add(depth, K, X_VTab @ X_TabC)
    xy = space.centres.reshape(*space.shape, 3)[:, :, 0, :2]
    footprint = np.hypot(xy[..., 0], xy[..., 1]) < radius + 0.005
    sdf = solid_sdf(volume, space, 2.0, 0.002, footprint, table_offset=VOXEL / 2)
    mesh = marching_cubes(sdf, space.start, VOXEL).apply_transform(invert(X_VTab))
    assert mesh.is_watertight
    assert abs(mesh.bounds[0, 2]) < 0.0005, mesh.bounds  # the base on the table plane
    assert abs(mesh.bounds[1, 2] - thickness) < 0.0015, mesh.bounds
    assert np.all(np.abs(mesh.extents[:2] - 2 * radius) < 0.006), mesh.extents


def test_a_table_seen_obliquely_fuses_on_its_plane():
    # Open3d truncates projected pixel coordinates; unless integrate() rounds them, a table seen
    # at 35 degrees fuses about a millimetre low, under a plate's floor a few millimetres thick.
    volume = new_volume(VOXEL)
    for azimuth in np.radians(np.arange(0, 360, 30)):
        elevation = np.radians(35)
        eye = 0.35 * np.array(
            [np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)]
        )
        X_TabC = look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))
        depth = _depth_of_disc(X_TabC, 0.0, 0.0)
        integrate(volume, depth, np.full((192, 256, 3), 128, np.uint8), K, X_TabC, 2.0, 2.5)
    coords, flat = volume.voxel_coordinates_and_flattened_indices()
    coords = coords.numpy()
    tsdf = volume.attribute("tsdf").reshape((-1,)).numpy()[flat.numpy()]
    column = np.all(np.abs(coords[:, :2]) < VOXEL / 2, axis=1) & (np.abs(coords[:, 2]) < 1.5 * VOXEL)
    z, value = coords[column, 2], tsdf[column]
    below, above = value[np.argmin(z)], value[np.argmax(z)]  # the voxels at -VOXEL and +VOXEL
    crossing = -VOXEL + 2 * VOXEL * below / (below - above)
    assert abs(crossing) < 0.0002, crossing


def _box_before_wall(smoothing_px: float) -> np.ndarray:
    """Depth (192, 256) of a box face at 0.5 m before a wall at 1.5 m, smoothed over the edge as a
    phone's LiDAR is (Gaussian, blind to the step)."""
    depth = np.full((192, 256), 1.5, np.float32)
    depth[48:144, 64:192] = 0.5
    if smoothing_px > 0:
        depth = cv2.GaussianBlur(depth, (0, 0), smoothing_px)
    return depth


def test_a_depth_ramp_smoothed_over_an_edge_neither_fuses_nor_carves():
    depth = _box_before_wall(1.3)
    confidence = np.full(depth.shape, 2, np.uint8)
    clean = clean_edges(depth, confidence, K, 1, 80.0)
    carving = facing(depth, K, 80.0)
    true = _box_before_wall(0.0)
    # The ramp's pixels are points off both surfaces: none is fused (but for the wall's corners,
    # within its noise at 1.5 m), and none that would carve into the box (its depth behind the face)
    # by more than 6 mm, which only the box's corners come near.
    off = np.abs(depth - true) > 0.02
    assert not np.any(off & (clean > 0)), np.argwhere(off & (clean > 0))[:5]
    into_box = (true == 0.5) & (depth > 0.5 + 0.006)
    assert into_box.any() and not np.any(into_box & carving)
    # Away from the outline both surfaces are kept whole.
    assert np.all(clean[60:132, 76:180] > 0) and np.all(clean[:30] > 0)


def test_an_oblique_wall_a_metre_off_is_kept():
    # A plane at 1 m seen at 60 degrees from its normal: its pixels step about 9 mm in depth, more
    # than a fixed centimetre-scale edge rule allows once noise is added, much less than an edge.
    u = np.mgrid[0:192, 0:256][1].astype(np.float32)
    x = (u - K[0, 2]) / K[0, 0]
    depth = (1.0 / (1.0 - np.tan(np.radians(60)) * x)).astype(np.float32)  # plane z = 1 + tan60 · X
    depth[(depth <= 0) | (depth > 3)] = 0
    depth += np.random.default_rng(0).normal(0, 0.003, depth.shape).astype(np.float32) * (depth > 0)
    near = (depth > 0.6) & (depth < 1.4)
    clean = clean_edges(depth, np.full(depth.shape, 2, np.uint8), K, 1, 80.0)
    assert (clean[near] > 0).mean() > 0.95, (clean[near] > 0).mean()


def test_completeness_counts_only_what_a_camera_saw():
    # A box with a deep narrow slot, seen from outside: the slot's inside is not measured.
    box = trimesh.creation.box([0.3, 0.3, 0.3])
    slot = trimesh.creation.box([0.3, 0.2, 0.02], trimesh.transformations.translation_matrix([0.02, 0, 0]))
    body = box.difference(slot)
    filled = box  # a reconstruction that closed the slot
    cameras = np.stack(
        [
            look_at(0.8 * np.array([np.cos(a), np.sin(a), 0.6]), np.zeros(3), np.array([0, 0, 1.0]))
            for a in np.radians(np.arange(0, 360, 45))
        ]
    )
    seen = seen_from(body, K, (256, 192), cameras)
    whole = chamfer(filled, body)[2]
    observed = chamfer(filled, body, b_seen=seen)[2]
    assert whole > 0.01 and observed < 0.0005, (whole, observed)
