"""The synthetic generator against its own ground truth, read back with independent readers."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from minimal_readers import read_r3d, read_stray

from spot_pipeline.metrics import mask_iou
from spot_pipeline.render import MeshRenderer
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.meshes import OBJECTS
from spot_pipeline.synth.tasks import TASKS, plan_demo, task_objects


def _capture(folder: Path, fmt: str) -> tuple[dict, Path]:
    if fmt == "stray":
        return read_stray(folder / "demos" / "demo_000"), folder / "gt" / "demo_000"
    return read_r3d(folder / "demos" / "demo_000.r3d"), folder / "gt" / "demo_000.r3d"


def _render_mask(mesh: trimesh.Trimesh, X_CO: np.ndarray, K: np.ndarray, size) -> np.ndarray:
    return MeshRenderer(mesh).depth(K, X_CO, size) > 0


@pytest.mark.parametrize("fmt", ["stray", "r3d"])
def test_capture_files_parse_with_independent_reader(synth_folders, fmt):
    cap, gt = _capture(synth_folders[fmt], fmt)
    info = json.loads((gt / "info.json").read_text())
    poses = np.load(gt / "poses.npz")
    n = info["frames"]
    assert n == 20
    assert cap["rgb_size"] == (320, 240)
    assert cap["depth"](0).shape == (120, 160) and cap["confidence"](0).shape == (120, 160)
    assert set(np.unique(cap["confidence"](0))) <= {0, 1, 2}
    assert len(cap["poses"]) == n and np.all(np.diff(cap["timestamps"]) > 0)
    if fmt == "stray":
        assert cap["header"] == ["timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw"]
    else:
        assert (cap["meta"]["dw"], cap["meta"]["dh"]) == (160, 120)
    # K of the depth image is K of the RGB scaled by the resolution ratio (pixel centres at integers).
    K_rgb, K_depth = np.array(info["K_rgb"]), np.array(info["K_depth"])
    assert np.allclose(cap["K"], K_rgb, atol=1e-4)
    assert np.isclose(K_depth[0, 0], K_rgb[0, 0] * 0.5)
    assert np.isclose(K_depth[0, 2], (K_rgb[0, 2] + 0.5) * 0.5 - 0.5)
    # Reported poses differ from the truth only by odometry drift (a few mm, a fraction of a degree).
    for i in range(n):
        drift = np.linalg.norm(cap["poses"][i][:3, 3] - poses["X_WC"][i][:3, 3])
        assert drift < 0.006
    # A known world point (the centre of the coaster's top) projects onto the coaster, at its depth.
    coaster = trimesh.load(synth_folders[fmt] / "gt" / "meshes" / "coaster.ply")
    p_W = poses["X_WO_target"][0] @ np.array([0.0, 0.0, coaster.bounds[1, 2], 1.0])
    for K, size, depth in ((cap["K"], (320, 240), None), (K_depth, (160, 120), cap["depth"](0))):
        p_C = np.linalg.inv(cap["poses"][0]) @ p_W
        u, v = (K @ p_C[:3])[:2] / p_C[2]
        truth = np.linalg.inv(poses["X_WC"][0]) @ p_W
        u_true, v_true = (K @ truth[:3])[:2] / truth[2]
        assert abs(u - u_true) < 3 and abs(v - v_true) < 3
        mask_dir = "masks_rgb" if depth is None else "masks"
        mask = cv2.imread(str(gt / mask_dir / "000000.png"), cv2.IMREAD_UNCHANGED)
        ys, xs = np.nonzero(mask == 3)
        assert abs(xs.mean() - u) < 0.15 * size[0] and abs(ys.mean() - v) < 0.15 * size[1]
        if depth is not None:
            ui, vi = int(np.rint(u)), int(np.rint(v))
            window = depth[vi - 1 : vi + 2, ui - 1 : ui + 2]
            assert np.median(window[window > 0]) == pytest.approx(p_C[2], abs=0.01)


@pytest.mark.parametrize("fmt", ["stray", "r3d"])
def test_depth_of_object_pixels_lies_on_posed_mesh(synth_folders, fmt):
    cap, gt = _capture(synth_folders[fmt], fmt)
    info = json.loads((gt / "info.json").read_text())
    poses = np.load(gt / "poses.npz")
    K = np.array(info["K_depth"])
    for role, instance in (("source", 2), ("target", 3)):
        mesh = trimesh.load(synth_folders[fmt] / "gt" / "meshes" / f"{info['objects'][role]}.ply")
        distances, depths = [], []
        for i in (0, 10, 19):
            depth = cap["depth"](i)
            mask = cv2.imread(str(gt / "masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED) == instance
            v, u = np.nonzero(mask & (depth > 0))
            z = depth[v, u]
            p_C = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
            X_OC = np.linalg.inv(poses[f"X_CO_{role}"][i])
            p_O = p_C @ X_OC[:3, :3].T + X_OC[:3, 3]
            distances.append(np.abs(trimesh.proximity.signed_distance(mesh, p_O)))
            depths.append(z)
        distances, depths = np.concatenate(distances), np.concatenate(depths)
        sigma = (
            info["depth_noise"]["sigma_base_m"] + info["depth_noise"]["sigma_quad"] * np.median(depths) ** 2
        )
        assert len(distances) > 100
        assert np.median(distances) < sigma + 0.001, (role, np.median(distances), sigma)


def test_mesh_rendered_at_pose_reproduces_mask(synth_folders):
    folder = synth_folders["stray"]
    gt = folder / "gt" / "demo_000"
    info = json.loads((gt / "info.json").read_text())
    poses = np.load(gt / "poses.npz")
    for role, instance in (("source", 2), ("target", 3)):
        mesh = trimesh.load(folder / "gt" / "meshes" / f"{info['objects'][role]}.ply")
        for key, mask_dir, size in (("K_depth", "masks", (160, 120)), ("K_rgb", "masks_rgb", (320, 240))):
            rendered = _render_mask(mesh, poses[f"X_CO_{role}"][0], np.array(info[key]), size)
            truth = cv2.imread(str(gt / mask_dir / "000000.png"), cv2.IMREAD_UNCHANGED) == instance
            assert mask_iou(rendered, truth) > 0.95, (role, key)


def test_ground_truth_events_and_scans(synth_folders):
    folder = synth_folders["stray"]
    info = json.loads((folder / "gt" / "demo_000" / "info.json").read_text())
    poses = np.load(folder / "gt" / "demo_000" / "poses.npz")
    g, r = info["grasp_frame"], info["release_frame"]
    assert 0 < g < r < info["frames"]
    X_TS = poses["X_TS"]
    assert np.allclose(X_TS[:g], X_TS[0])  # at rest before the grasp
    final = X_TS[-1][:3, 3]
    assert np.linalg.norm(final[:2]) < 0.02 and final[2] == pytest.approx(0.006, abs=1e-3)
    assert poses["hand_visible"][g : r + 1].all()
    manifest = (folder / "spot.yaml").read_text()
    assert "scan: scans/mug_scan" in manifest and "scan: scans/coaster_scan" in manifest
    scan = np.load(folder / "gt" / "mug_scan" / "poses.npz")
    centre = scan["X_WO_object"][0][:3, 3]
    distances = np.linalg.norm(scan["X_WC"][:, :3, 3] - centre, axis=1)
    assert distances.min() > 0.2 and distances.max() < 0.6


@pytest.mark.parametrize("task", list(TASKS))
def test_task_constraints_hold_in_ground_truth(task):
    spec = TASKS[task]
    source, target = task_objects(spec)
    for seed in range(8):
        motion = plan_demo(spec, source, target, np.random.default_rng(seed), fps=30.0)
        R = motion.X_TS[:, :3, :3]
        tilt = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))  # source z against target z
        frames = np.arange(len(tilt))
        if task == "pour-water":
            start, end = motion.segments["tilt"][0], motion.segments["untilt"][1]
            outside = (frames < start) | (frames > end)
            assert tilt[outside].max() < 10.0
            assert 58.0 < tilt[start : end + 1].max() < 92.0
            # the spout tip stays over the mug while pouring
            tip = np.append(source.points["spout_tip"], 1.0)
            tips = motion.X_TS[motion.segments["pour"][0] : motion.segments["pour"][1]] @ tip
            assert np.linalg.norm(tips[:, :2], axis=1).max() < target.dims["inner_radius"]
        elif task == "plate-into-oven":
            assert tilt.max() < 10.0
            final = motion.X_TS[-1][:3, 3]
            assert final[0] < target.dims["depth"] / 2 and final[2] == pytest.approx(
                target.dims["slot_z"], abs=1e-3
            )
        elif task == "plant-in-vase":
            c, r, h = target.dims["clearance"], source.dims["radius"], source.dims["pot_height"]
            inside = (motion.X_TS[:, 2, 3] < target.dims["height"]) & (frames >= motion.segments["align"][0])
            assert inside.any()
            # worst rim point of the pot: axis offset plus the sideways lean of the pot over its height
            offset = np.linalg.norm(motion.X_TS[inside, :2, 3], axis=1)
            lean = np.sin(np.radians(tilt[inside])) * h + (1 - np.cos(np.radians(tilt[inside]))) * r
            assert (offset + lean).max() < c
            a, b = motion.segments["insert"]
            assert np.ptp(motion.X_TS[a : b + 1, :2, 3], axis=0).max() < c / 2  # vertical final approach
        else:
            final = motion.X_TS[-1][:3, 3]
            assert np.linalg.norm(final[:2]) < 0.02 and tilt.max() < 10.0
        assert 0 < motion.grasp_frame < motion.release_frame < len(tilt)


def test_meshes_are_watertight_metric_and_coloured():
    for name, make in OBJECTS.items():
        mesh = make().mesh
        assert mesh.is_watertight, name
        assert 0.005 < mesh.extents.max() < 0.45, name
        assert abs(mesh.bounds[0, 2]) < 1e-6, name  # base on z = 0
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
        assert colours.std() > 5, name  # textured, not flat


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_generation_is_deterministic(tmp_path):
    config = dict(rgb_size=(96, 72), depth_size=(48, 36), fps=5.0, duration=1.0, scan_frames=10)
    for name in ("a", "b"):
        generate(SynthConfig("plate-into-oven", demos=1, seed=7, objects="mesh", **config), tmp_path / name)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")


def test_generated_folder_is_a_valid_capture_folder(synth_folders):
    from spot_pipeline.manifest import load_manifest

    for fmt, folder in synth_folders.items():
        manifest = load_manifest(folder)
        suffix = ".r3d" if fmt == "r3d" else ""
        assert [c.id for c in manifest.demos] == [f"demo_000{suffix}"]
        assert sorted(c.id for c in manifest.scans) == [f"coaster_scan{suffix}", f"mug_scan{suffix}"]
        expected = {"stray": "stray", "r3d": "record3d", "folder": "folder"}[fmt]
        assert {c.format for c in manifest.captures.values()} == {expected}


def test_synth_recording_has_scene_cameras_and_trajectories(tmp_path):
    from rerun.chunk import RrdReader

    config = dict(rgb_size=(96, 72), depth_size=(48, 36), fps=5.0, duration=2.0, scan_frames=10)
    generate(SynthConfig("mug-on-coaster", demos=1, seed=1, rrd=True, **config), tmp_path)
    rows: dict[str, int] = {}
    for chunk in RrdReader(tmp_path / "synth.rrd").stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/synth/demo_000/world/mug/mesh"] == 1
    assert rows["/synth/demo_000/world/trajectories/mug"] == 1
    assert rows["/synth/demo_000/world/trajectories/camera"] == 1
    assert rows["/synth/demo_000/world/camera/rgb"] == 2  # every fifth of 10 frames
    assert rows["/synth/mug_scan/world/mug/mesh"] == 1
