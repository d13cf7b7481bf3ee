"""Reconstruct: a metric, watertight, coloured mesh per object from its scan (or the given mesh)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from spot_pipeline import viz
from spot_pipeline.camera import EDGE_ON_DEG
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, make_pose, rotation_distance
from spot_pipeline.manifest import UNITS
from spot_pipeline.reconstruct.fuse import decimate
from spot_pipeline.reconstruct.isolate import isolate_object
from spot_pipeline.reconstruct.refine import refine_poses, refine_poses_graph
from spot_pipeline.reconstruct.scan import FusionConfig, fuse_object, masked_points
from spot_pipeline.reconstruct.sfm import estimate_poses

NAME = "reconstruct"
VERSION = "2"
SCOPE = "object"
UPSTREAM = ("ingest",)
READS_RAW = True  # the mesh file, when the manifest gives one
LIBRARIES = ("spot_pipeline.reconstruct", "spot_pipeline.camera")
PUBLISH = {"mesh.ply": "meshes/{subject}.ply", "object.json": "meshes/{subject}.json"}


@dataclass
class Params:
    """Parameters of the reconstruct stage."""

    voxel_size: float = 0.0015  # the finest voxel; large objects get coarser ones (below)
    max_voxels_across: int = 120  # voxel = max(voxel_size, object size / this)
    trunc_voxels: float = 2.5  # a wider band thickens objects where rays graze them
    depth_max: float = 2.0  # scans of large objects are taken from further away
    weight_threshold: float = 2.0
    cut_height: float = 0.002  # below this the object blurs into the table: the layer above is extruded
    max_triangles: int = 40000  # decimation budget (0 = keep all)
    refine_poses: bool = True  # pose graph + frame-to-model alignment before the final fusion
    keyframe_step: int = 3  # the pose graph's nodes: every this many frames
    icp_distance: float = 0.01
    refine_prior_deg: float = 1.0  # the drift expected: corrections beyond it need evidence
    refine_prior_mm: float = 5.0
    refine_smooth_frames: float = 3.0  # drift is slow: corrections are smoothed over this many frames
    margin: float = 0.01  # around the object's footprint when masking frames
    min_confidence: int = 1  # LiDAR confidence below this is not fused (the sensor's 'low')
    # A depth step to a neighbour steeper than a surface seen this edge-on marks an edge pixel, not
    # fused; a pixel whose surface is seen more edge-on (a ramp smoothed over an edge) does not carve.
    max_view_angle_deg: float = EDGE_ON_DEG


def context(manifest, subject: str) -> dict:
    """The object's units (a given mesh is scaled by them)."""
    spec = next(o for o in manifest.objects.values() if o.name == subject)
    return {"units": spec.units, "given": spec.mesh is not None}


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Load the given mesh, or isolate the object in its scan, fuse, refine the poses, fuse again."""
    if inputs.raw:
        _given_mesh(inputs.raw[0], UNITS[inputs.context["units"]], out_dir, rec)
        return
    capture = Capture(inputs["ingest"].path)
    X_WC, use, estimated = capture.X_WC.copy(), None, None
    if not capture.meta.get("has_poses", True):
        X_WC, use, estimated = estimate_poses(capture)
    region = isolate_object(capture, X_WC=X_WC, use=use)
    viz.log_pose(rec, "world/table", region.X_WTab, static=True)
    viz.log_points(rec, "world/table/isolated", region.points_Tab, region.colors, static=True)
    size = max(float(np.ptp(region.footprint, axis=0).max()), region.height)
    config = FusionConfig(
        voxel=max(params.voxel_size, size / params.max_voxels_across),
        trunc_voxels=params.trunc_voxels,
        depth_max=params.depth_max,
        weight_threshold=params.weight_threshold,
        cut_height=params.cut_height,
        margin=params.margin,
        min_confidence=params.min_confidence,
        max_view_angle_deg=params.max_view_angle_deg,
    )
    refinement = None
    before = X_WC.copy()
    if params.refine_poses:
        X_WC = _refine(capture, region, X_WC, config, params, use)
        refinement = _moved(before, X_WC, (region.X_WTab @ [0.0, 0.0, region.height / 2, 1.0])[:3])
        region = isolate_object(capture, X_WC=X_WC, use=use)  # the table, seen through the refined poses
    fused = fuse_object(capture, region, X_WC, config, use=use)
    if len(fused.mesh.faces) == 0:
        raise InputError(capture.root, "the object's depth fused into no surface")
    mesh = fused.mesh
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
        "voxel_m": config.voxel,
        "frames": len(capture),
        "pose_refinement": refinement,
        "estimated_poses": estimated,
    }
    (out_dir / "object.json").write_text(json.dumps(info, indent=2))
    np.save(out_dir / "refined_X_WC.npy", X_WC)
    _log(rec, mesh, X_WO, capture, X_WC, before, refinement)


def _refine(
    capture: Capture, region, X_WC: np.ndarray, config: FusionConfig, params: Params, use
) -> np.ndarray:
    """Camera poses refined by the keyframe pose graph, then by frame-to-model alignment."""
    X_TabW = invert(region.X_WTab)
    keyframes = np.arange(0, len(capture), params.keyframe_step)
    if use is not None:
        keyframes = keyframes[use[keyframes]]
    points = masked_points(capture, region, X_WC, config, keyframes)
    prior = {"prior_deg": params.refine_prior_deg, "prior_m": params.refine_prior_mm / 1000}
    X_TabC = refine_poses_graph(points, X_TabW @ X_WC, **prior)
    fused = fuse_object(
        capture, region, region.X_WTab @ X_TabC, config, keep_points=True, label="fuse 1", use=use
    )
    if len(fused.mesh.faces) == 0:
        raise InputError(capture.root, "the object's depth fused into no surface")
    X_TabC = refine_poses(
        fused.surface,
        fused.points_Tab,
        X_TabC,
        params.icp_distance,
        smooth_frames=params.refine_smooth_frames,
        **prior,
    )
    return region.X_WTab @ X_TabC


def _moved(X_before: np.ndarray, X_after: np.ndarray, centre_W: np.ndarray) -> dict:
    """How far the refinement moved the cameras, and the object as each frame saw it (mm, degrees)."""
    moved = np.linalg.norm(X_after[:, :3, 3] - X_before[:, :3, 3], axis=1) * 1000
    turned = np.degrees(rotation_distance(X_after[:, :3, :3], X_before[:, :3, :3]))
    corrections = X_after @ invert(X_before)  # (N, 4, 4) world-frame correction per frame
    shifted = (
        np.linalg.norm(corrections[:, :3, :3] @ centre_W + corrections[:, :3, 3] - centre_W, axis=1) * 1000
    )
    return {
        "camera_mean_mm": round(float(moved.mean()), 2),
        "camera_max_mm": round(float(moved.max()), 2),
        "mean_deg": round(float(turned.mean()), 3),
        "max_deg": round(float(turned.max()), 3),
        "object_mean_mm": round(float(shifted.mean()), 2),
        "object_max_mm": round(float(shifted.max()), 2),
    }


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
    rec,
    mesh: trimesh.Trimesh,
    X_WO: np.ndarray,
    capture: Capture,
    X_WC: np.ndarray,
    X_WC_before: np.ndarray,
    refinement: dict | None,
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
        viz.log_trajectory(rec, "world/scan_cameras_before_refinement", X_WC_before[:, :3, 3])
        viz.log_text(rec, "pose_refinement", json.dumps(refinement))
