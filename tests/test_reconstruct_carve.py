"""The solid from fusion and carving: a part thinner than a voxel lying on the table survives."""

from __future__ import annotations

import numpy as np

from spot_pipeline.camera import look_at
from spot_pipeline.geometry import invert
from spot_pipeline.reconstruct.carve import FreeSpace, marching_cubes, solid_sdf
from spot_pipeline.reconstruct.fuse import integrate, new_volume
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
