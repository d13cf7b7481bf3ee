"""Reconstruct: a metric, watertight, coloured mesh per object from its scan (or the given mesh)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from spot_pipeline import progress, viz
from spot_pipeline.camera import backproject
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, make_pose, transform_points
from spot_pipeline.manifest import UNITS
from spot_pipeline.reconstruct.fuse import clean_edges, decimate, fuse_frames, solid_mesh
from spot_pipeline.reconstruct.isolate import footprint_raster, isolate_object, region_mask
from spot_pipeline.reconstruct.refine import refine_poses

NAME = "reconstruct"
VERSION = "1"
SCOPE = "object"
UPSTREAM = ("ingest",)
READS_RAW = True  # the mesh file, when the manifest gives one
LIBRARIES = ("spot_pipeline.reconstruct",)
PUBLISH = {"mesh.ply": "meshes/{subject}.ply", "object.json": "meshes/{subject}.json"}


@dataclass
class Params:
    """Parameters of the reconstruct stage."""

    voxel_size: float = 0.0015  # the finest voxel; large objects get coarser ones (below)
    max_voxels_across: int = 120  # voxel = max(voxel_size, object size / this)
    trunc_voxels: float = 2.5  # a wider band thickens objects where rays graze them
    depth_max: float = 2.0  # scans of large objects are taken from further away
    weight_threshold: float = 2.0
    cut_height: float = 0.004  # below this the object blurs into the table; closed flat instead
    max_triangles: int = 40000  # decimation budget (0 = keep all)
    refine_poses: bool = False  # frame-to-model ICP; not yet reliable (see the closing note)
    icp_distance: float = 0.01
    refine_prior_deg: float = 0.5  # how far a correction may turn a camera before the prior resists
    refine_prior_mm: float = 5.0
    refine_smooth_frames: float = 3.0  # drift is slow: corrections are smoothed over this many frames
    margin: float = 0.01  # around the object's footprint when masking frames
    min_confidence: int = 2  # LiDAR confidence below this is not fused (edges, flying pixels)
    edge_jump: float = 0.01  # depth steps to a neighbour above this mark edge pixels, not fused
    icp_ring: float = 0.05  # table around the object used to anchor the pose refinement


def context(manifest, subject: str) -> dict:
    """The object's units (a given mesh is scaled by them)."""
    spec = next(o for o in manifest.objects.values() if o.name == subject)
    return {"units": spec.units, "given": spec.mesh is not None}


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Load the given mesh, or isolate the object in its scan, fuse, refine, close and decimate."""
    if inputs.raw:
        _given_mesh(inputs.raw[0], UNITS[inputs.context["units"]], out_dir, rec)
        return
    capture = Capture(inputs["ingest"].path)
    region = isolate_object(capture)
    viz.log_pose(rec, "world/table", region.X_WTab, static=True)
    viz.log_points(rec, "world/table/isolated", region.points_Tab, region.colors, static=True)
    raster = footprint_raster(region, params.margin)
    X_TabW = invert(region.X_WTab)

    ring = footprint_raster(region, params.icp_ring)

    def masked(X_WC_all: np.ndarray, label: str, with_table: bool = False):
        for frame in progress.track(capture.frames(), total=len(capture), unit="frames", description=label):
            X = X_WC_all[frame.index]
            depth = clean_edges(frame.depth, frame.confidence, params.min_confidence, params.edge_jump)
            if with_table:
                mask = region_mask(region, depth, frame.K, X, params.icp_ring, min_height=-0.02, raster=ring)
            else:
                mask = region_mask(region, depth, frame.K, X, params.margin, raster=raster, ring=ring)
            yield np.where(mask, depth, 0.0), frame.rgb, frame.K, X

    size = max(float(np.ptp(region.footprint, axis=0).max()), region.height)
    voxel = max(params.voxel_size, size / params.max_voxels_across)
    X_WC = capture.X_WC.copy()
    refinement = None
    if params.refine_poses:
        first = fuse_frames(
            masked(X_WC, "fuse", with_table=True),
            voxel,
            params.depth_max,
            params.trunc_voxels,
            params.weight_threshold,
            np.eye(4),
        )
        if len(first.faces) == 0:
            raise InputError(capture.root, "the object's depth fused into no surface")
        points = []
        for depth, _, K, X in masked(X_WC, "refine", with_table=True):
            points.append(transform_points(X, backproject(K, depth)))
        X_WC, refinement = refine_poses(
            first,
            points,
            X_WC,
            params.icp_distance,
            prior_deg=params.refine_prior_deg,
            prior_m=params.refine_prior_mm / 1000,
            smooth_frames=params.refine_smooth_frames,
        )
    mesh = fuse_frames(
        masked(X_WC, "fuse"),
        voxel,
        params.depth_max,
        params.trunc_voxels,
        params.weight_threshold,
        X_TabW,
    )
    if len(mesh.faces) == 0:
        raise InputError(capture.root, "the object's depth fused into no surface")
    mesh = solid_mesh(mesh, voxel, params.cut_height)
    simplified = decimate(mesh, params.max_triangles)
    mesh = simplified if simplified.is_watertight else mesh  # never trade closedness for size
    # Object frame: the bounding-box centre on the table plane, z up along the table normal.
    low, high = mesh.bounds
    centre = make_pose(t=[(low[0] + high[0]) / 2, (low[1] + high[1]) / 2, 0.0])
    mesh.apply_transform(invert(centre))
    X_WO = region.X_WTab @ centre
    mesh.export(out_dir / "mesh.ply")
    info = {
        "source": "scan",
        "frame": "bounding-box centre on the table plane, z up along its normal",
        "X_WO": X_WO.tolist(),
        "extents_m": mesh.extents.tolist(),
        "watertight": bool(mesh.is_watertight),
        "triangles": len(mesh.faces),
        "voxel_m": voxel,
        "frames": len(capture),
        "pose_refinement": refinement,
    }
    (out_dir / "object.json").write_text(json.dumps(info, indent=2))
    np.save(out_dir / "refined_X_WC.npy", X_WC)
    _log(rec, mesh, X_WO, capture, X_WC, refinement)


def _given_mesh(path: Path, scale: float, out_dir: Path, rec) -> None:
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise InputError(path, f"cannot read the mesh ({type(exc).__name__})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(path, "holds no triangles")
    loaded.apply_scale(scale)
    if loaded.extents.max() > 2.0 or loaded.extents.max() < 0.005:
        raise InputError(path, f"is {loaded.extents.max():.3f} m across after scaling; check its units")
    loaded.export(out_dir / "mesh.ply")
    info = {
        "source": "given",
        "frame": "the mesh file's own",
        "scale": scale,
        "extents_m": loaded.extents.tolist(),
        "watertight": bool(loaded.is_watertight),
        "triangles": len(loaded.faces),
    }
    (out_dir / "object.json").write_text(json.dumps(info, indent=2))
    visual = loaded.visual.to_color() if hasattr(loaded.visual, "to_color") else loaded.visual
    colors = np.asarray(visual.vertex_colors)[:, :3]
    viz.log_mesh(rec, "object/mesh", loaded.vertices, loaded.faces, colors)


def _log(
    rec, mesh: trimesh.Trimesh, X_WO: np.ndarray, capture: Capture, X_WC: np.ndarray, refinement: dict | None
) -> None:
    viz.log_pose(rec, "world/object", X_WO, static=True)
    viz.log_mesh(
        rec, "world/object/mesh", mesh.vertices, mesh.faces, np.asarray(mesh.visual.vertex_colors)[:, :3]
    )
    viz.log_trajectory(rec, "world/scan_cameras", X_WC[:, :3, 3])
    for i in range(0, len(capture), max(len(capture) // 8, 1)):
        frame = capture.frame(i)
        h, w = frame.depth.shape
        rec.set_frame(i)
        viz.log_camera(rec, "world/camera", frame.K, w, h, X_WC[i])
        viz.log_image(rec, "world/camera/rgb", frame.rgb)
    if refinement:
        viz.log_text(rec, "pose_refinement", json.dumps(refinement))
