"""Where a reconstructed mesh's frame lies on the true object, for scoring scanned meshes against the truth.

A mesh reconstructed from a scan has its own frame (its bounding-box centre on the table plane);
the generator's truth is in the true mesh's frame. The benchmarks express the pipeline's poses in
the true frame: X_CO_true = X_CO_mesh · X_MO, with X_MO the true frame in the mesh's frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from spot_pipeline.geometry import invert
from spot_pipeline.metrics import chamfer, rigid_fit, seen_from

ICP_SAMPLES = 6000
ICP_DISTANCE_M = 0.01


def scan_frame(folder: Path, name: str, entry_out: Path) -> np.ndarray:
    """X_OM: the reconstructed mesh's frame in the true object frame, from the scan's true poses."""
    info = json.loads((entry_out / "object.json").read_text())
    gt = np.load(folder / "gt" / f"{name}_scan" / "poses.npz")
    X_trueW = np.eye(4)
    if info.get("estimated_poses"):  # SfM's own world: mapped by the fit of the camera centres
        estimated = np.load(entry_out / "refined_X_WC.npy")[:, :3, 3]
        X_trueW, _ = rigid_fit(estimated, gt["X_WC"][:, :3, 3])
    return invert(gt["X_WO_object"][0]) @ X_trueW @ np.array(info["X_WO"])


def _cloud(mesh: trimesh.Trimesh, seed: int) -> o3d.geometry.PointCloud:
    points, faces = trimesh.sample.sample_surface(mesh, ICP_SAMPLES, seed=seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(mesh.face_normals[faces])
    return cloud


def fitted_frame(mesh: trimesh.Trimesh, truth: trimesh.Trimesh, X_OM: np.ndarray) -> np.ndarray:
    """X_OM refined by point-to-plane ICP of the reconstructed surface onto the true one."""
    result = o3d.pipelines.registration.registration_icp(
        _cloud(mesh, 1),
        _cloud(truth, 2),
        ICP_DISTANCE_M,
        X_OM,
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
    )
    return np.asarray(result.transformation) if result.fitness > 0.3 else X_OM


def true_frames(folder: Path, plan) -> dict[str, np.ndarray]:
    """Per object name, X_MO: the true object frame in the frame of the mesh the pipeline used."""
    out = {}
    for node in plan.nodes:
        if node.stage.name != "reconstruct" or not plan.cache.has("reconstruct", node.key):
            continue
        entry = plan.cache.entry_dir("reconstruct", node.key) / "out"
        info = json.loads((entry / "object.json").read_text())
        if info.get("source") != "scan":
            out[node.subject] = np.eye(4)  # a given mesh keeps the file's frame: the truth's
            continue
        mesh = trimesh.load(entry / "mesh.ply", force="mesh")
        truth = trimesh.load(folder / "gt" / "meshes" / f"{node.subject}.ply", force="mesh")
        out[node.subject] = invert(fitted_frame(mesh, truth, scan_frame(folder, node.subject, entry)))
    return out


def reconstruction_rows(folder: Path, plan) -> list[dict]:
    """Per scanned object of a plan, `compare_reconstruction`'s row."""
    rows = []
    for node in plan.nodes:
        if node.stage.name != "reconstruct" or not plan.cache.has("reconstruct", node.key):
            continue
        entry = plan.cache.entry_dir("reconstruct", node.key) / "out"
        if json.loads((entry / "object.json").read_text()).get("source") == "scan":
            rows.append(compare_reconstruction(folder, node.subject, entry))
    return rows


def compare_reconstruction(folder: Path, name: str, entry_out: Path) -> dict:
    """A reconstruction against the true mesh, placed by the scan's true poses (no fitting).

    Chamfer distance (mm) with completeness over the part of the true surface the scan's cameras saw
    (what no view reached, such as the inside of a narrow slot, no reconstruction can know), and
    over the whole surface beside it; the extent error as a share of the object's size.
    """
    mesh = trimesh.load(entry_out / "mesh.ply", force="mesh")
    truth = trimesh.load(folder / "gt" / "meshes" / f"{name}.ply", force="mesh")
    mesh.apply_transform(scan_frame(folder, name, entry_out))
    seen = _seen_by_scan(folder, name, truth)
    distance, accuracy, completeness = (1000 * v for v in chamfer(mesh, truth, b_seen=seen))
    whole, _, whole_completeness = (1000 * v for v in chamfer(mesh, truth))
    samples = trimesh.sample.sample_surface(truth, 4000, seed=3)[0]
    size = float(truth.extents.max())
    return {
        "object": name,
        "size_m": round(size, 3),
        "chamfer_mm": round(distance, 2),
        "accuracy_mm": round(accuracy, 2),
        "completeness_mm": round(completeness, 2),
        "seen_share": round(float(seen(samples).mean()), 3),
        "chamfer_whole_mm": round(whole, 2),
        "completeness_whole_mm": round(whole_completeness, 2),
        "extent_ratio": [round(float(r), 3) for r in mesh.extents / truth.extents],
        "extent_error_of_size": round(float(np.abs(mesh.extents - truth.extents).max() / size), 4),
        "watertight": bool(mesh.is_watertight),
    }


RECONSTRUCTION_HEADER = (
    "| task | object | Chamfer mm | accuracy mm | completeness mm | seen | Chamfer (whole) mm "
    "| extent error | watertight |"
)


def reconstruction_cells(row: dict) -> str:
    """A `compare_reconstruction` row as the table cells after the task's."""
    return (
        f"{row['object']} | {row['chamfer_mm']:.2f} | {row['accuracy_mm']:.2f} | "
        f"{row['completeness_mm']:.2f} | "
        f"{100 * row['seen_share']:.0f}% | {row['chamfer_whole_mm']:.2f} | "
        f"{100 * row['extent_error_of_size']:.1f}% | {row['watertight']}"
    )


def _seen_by_scan(folder: Path, name: str, truth: trimesh.Trimesh):
    """Which points of the true mesh (its frame) the scan's true depth cameras saw."""
    gt = folder / "gt" / f"{name}_scan"
    info = json.loads((gt / "info.json").read_text())
    poses = np.load(gt / "poses.npz")
    X_OC = np.einsum("ij,njk->nik", invert(poses["X_WO_object"][0]), poses["X_WC"])
    return seen_from(truth, np.array(info["K_depth"]), tuple(info["depth_size"]), X_OC)
