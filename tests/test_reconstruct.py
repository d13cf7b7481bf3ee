"""Reconstruct: meshes from synthetic scans against the true meshes, and given meshes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from spot_pipeline import runner
from spot_pipeline.errors import InputError
from spot_pipeline.metrics import chamfer, rigid_fit
from spot_pipeline.synth.generate import SynthConfig, generate


def _scan_folder(folder: Path, **overrides) -> Path:
    """The two object scans of mug-on-coaster at LiDAR resolution (no demos)."""
    config = dict(demos=0, seed=5, rgb_size=(320, 240), depth_size=(256, 192), scan_frames=60)
    generate(SynthConfig("mug-on-coaster", **{**config, **overrides}), folder)
    return folder


@pytest.fixture(scope="module", params=["none", "phone"])
def scan_folder(request, tmp_path_factory) -> Path:
    """Scans with the default odometry drift (4 mm / 0.25°), in the easy case and through the phone."""
    return _scan_folder(tmp_path_factory.mktemp(f"scans-{request.param}"), realism=request.param)


def _size_bound(realism: str, voxel: float, size: float) -> float:
    """The extent error allowed, as a share of the object's size.

    Without the phone's effects the extents are right to the fusion's resolution: a voxel layer more
    or less on either side (a mug's rim, seen edge-on, decides by one layer from run to run). The
    phone's LiDAR smooths depth edges outwards, and the fused footprint grows by a few millimetres
    (the coaster: 4 mm of 110). The Chamfer bound holds for both.
    """
    return 2 * voxel / size if realism == "none" else 0.05


def _reconstruct(
    folder: Path, overrides: dict | None = None
) -> dict[str, tuple[trimesh.Trimesh, dict, Path]]:
    plan = runner.make_plan(
        folder, overrides={"reconstruct": overrides} if overrides else None, until="reconstruct"
    )
    outcomes = runner.run_plan(plan)
    assert all(o.status in ("computed", "cached") for o in outcomes), [str(o.error) for o in outcomes]
    out = {}
    for node in plan.nodes:
        if node.stage.name == "reconstruct":
            entry = plan.cache.entry_dir("reconstruct", node.key) / "out"
            out[node.subject] = (
                trimesh.load(entry / "mesh.ply"),
                json.loads((entry / "object.json").read_text()),
                entry,
            )
    return out


def _errors(
    folder: Path, name: str, mesh: trimesh.Trimesh, info: dict, X_trueW: np.ndarray | None = None
) -> tuple[float, np.ndarray]:
    """Chamfer distance (m) to the true mesh and the extent errors relative to the object's size.

    X_trueW maps the reconstruction's world into the true one (identity: they are the same).
    """
    truth = trimesh.load(folder / "gt" / "meshes" / f"{name}.ply")
    X_WO_true = np.load(folder / "gt" / f"{name}_scan" / "poses.npz")["X_WO_object"][0]
    X_trueW = np.eye(4) if X_trueW is None else X_trueW
    mesh = mesh.copy()
    mesh.apply_transform(
        np.linalg.inv(X_WO_true) @ X_trueW @ np.array(info["X_WO"])
    )  # the known frame transform
    return chamfer(mesh, truth)[0], np.abs(mesh.extents - truth.extents) / truth.extents.max()


def test_scanned_meshes_match_ground_truth(scan_folder):
    realism = json.loads((scan_folder / "gt" / "mug_scan" / "info.json").read_text())["realism"]
    for name, (mesh, info, _) in _reconstruct(scan_folder).items():
        assert mesh.is_watertight, name
        distance, size_error = _errors(scan_folder, name, mesh, info)
        assert distance < 0.003, (name, distance)
        size = trimesh.load(scan_folder / "gt" / "meshes" / f"{name}.ply").extents.max()
        bound = _size_bound(realism, info["voxel_m"], size)
        assert np.all(size_error < bound), (name, size_error, bound)
        assert info["pose_refinement"]["object_mean_mm"] > 0
        assert (scan_folder / "spot-out" / "meshes" / f"{name}.ply").is_file()


def test_refinement_undoes_strong_odometry_drift(tmp_path):
    folder = _scan_folder(tmp_path / "drift", drift_m=0.005, drift_deg=1.0)
    unrefined = _reconstruct(folder, {"refine_poses": False})["mug"]
    refined = _reconstruct(folder)["mug"]
    before, _ = _errors(folder, "mug", *unrefined[:2])
    after, _ = _errors(folder, "mug", *refined[:2])
    # Refined, the mesh is within 2 mm of the truth, and the drift's error at least a third undone.
    assert after < 0.002 and after < 0.67 * before, (before, after)


def test_scan_without_poses_is_reconstructed_by_structure_from_motion(tmp_path):
    # The easy case: through the phone's blur and noise SfM registers fewer frames (42 of 60 here).
    folder = _scan_folder(tmp_path / "sfm", fmt="folder", drift_m=0.0, drift_deg=0.0, realism="none")
    for poses in folder.glob("**/poses.txt"):
        poses.unlink()
    # Only the mug goes through SfM (the slow part); the coaster is given as its mesh.
    shutil.rmtree(folder / "scans" / "coaster_scan")
    manifest = folder / "spot.yaml"
    lines = manifest.read_text().splitlines()
    lines = [
        "  target: {name: coaster, mesh: gt/meshes/coaster.ply, units: m}"
        if "name: coaster" in line
        else line
        for line in lines
    ]
    manifest.write_text("\n".join(lines) + "\n")
    mesh, info, entry = _reconstruct(folder)["mug"]
    assert info["estimated_poses"]["registered"] >= 50
    # SfM has a world of its own: the rigid fit of its camera centres to the true ones maps it.
    estimated = np.load(entry / "refined_X_WC.npy")[:, :3, 3]
    true = np.load(folder / "gt" / "mug_scan" / "poses.npz")["X_WC"][:, :3, 3]
    X_trueW, residual = rigid_fit(estimated, true)
    assert residual < 0.01
    distance, size_error = _errors(folder, "mug", mesh, info, X_trueW)
    assert distance < 0.005, distance
    assert np.all(size_error < 0.03), size_error


def _folder_with_mug_in_mm(tmp_path: Path) -> tuple[Path, trimesh.Trimesh]:
    """A tiny folder whose manifest gives the meshes; and the mug scaled to millimetres."""
    folder = tmp_path / "f"
    config = SynthConfig(
        "mug-on-coaster",
        demos=1,
        seed=2,
        objects="mesh",
        rgb_size=(96, 72),
        depth_size=(48, 36),
        fps=5.0,
        duration=1.0,
    )
    generate(config, folder)
    mug = trimesh.load(folder / "meshes" / "mug.ply")
    mug.apply_scale(1000.0)
    return folder, mug


def test_given_mesh_keeps_its_frame_and_is_scaled_by_units(tmp_path):
    folder, mug = _folder_with_mug_in_mm(tmp_path)
    mug.export(folder / "meshes" / "mug_mm.obj")
    manifest = folder / "spot.yaml"
    manifest.write_text(
        manifest.read_text().replace("meshes/mug.ply, units: m", "meshes/mug_mm.obj, units: mm")
    )
    mesh, info, _ = _reconstruct(folder)["mug"]
    truth = trimesh.load(folder / "gt" / "meshes" / "mug.ply")
    assert info["source"] == "given" and info["scale"] == 0.001
    assert np.allclose(mesh.bounds, truth.bounds, atol=1e-6)


def test_given_mesh_in_wrong_units_is_reported(tmp_path):
    folder, mug = _folder_with_mug_in_mm(tmp_path)
    mug.export(folder / "meshes" / "mug.ply")  # millimetres, but the manifest says metres
    plan = runner.make_plan(folder, until="reconstruct")
    outcome = next(o for o in runner.run_plan(plan) if o.subject == "mug")
    assert isinstance(outcome.error, InputError)
    assert "check its units" in str(outcome.error)


def test_benchmarks_place_the_truth_in_a_reconstructed_mesh_frame(scan_folder):
    from spot_pipeline.bench.meshes import true_frames

    reconstructed = _reconstruct(scan_folder)
    frames = true_frames(scan_folder, runner.make_plan(scan_folder, until="reconstruct"))
    for name, (mesh, info, _) in reconstructed.items():
        truth = trimesh.load(scan_folder / "gt" / "meshes" / f"{name}.ply")
        placed = mesh.copy()
        placed.apply_transform(np.linalg.inv(frames[name]))  # mesh frame → true object frame
        fitted = chamfer(placed, truth)[0]
        from_scan, _ = _errors(scan_folder, name, mesh, info)
        assert fitted <= from_scan + 2e-4, (name, fitted, from_scan)  # the fit only tightens it
        assert fitted < 0.003, (name, fitted)
        # The frame the mesh documents (its box centre on the table) is near the true base centre.
        assert np.linalg.norm(frames[name][:3, 3]) < 0.03, (name, frames[name][:3, 3])
