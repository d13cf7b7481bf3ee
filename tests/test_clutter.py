"""`synth clutter`: a settled cluttered table, checked against its ground truth on the real meshes."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from spot_pipeline.geometry import invert
from spot_pipeline.manifest import load_manifest
from spot_pipeline.synth.clutter import ClutterConfig, arrange, generate_clutter, minimum_objects

TINY = {"rgb_size": (128, 96), "depth_size": (64, 48), "frames": 10, "realism": "none"}
SURFACE_POINTS = 3000


@pytest.fixture(scope="module")
def clutter(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("clutter")
    return out, generate_clutter(ClutterConfig(seed=0, **TINY), out)


def _truth(out: Path) -> dict:
    return json.loads((out / "gt" / "clutter.json").read_text())


def _posed_meshes(out: Path) -> dict[str, trimesh.Trimesh]:
    """Each object's gt mesh at its frame-0 gt pose, in the table frame (z up, table top at z = 0)."""
    poses = np.load(out / "gt" / "clutter_000" / "poses.npz")
    X_TabW = invert(poses["X_WTab"])
    meshes = {}
    for entry in _truth(out)["objects"]:
        mesh = trimesh.load(out / "gt" / entry["mesh"], force="mesh")
        mesh.apply_transform(X_TabW @ poses[f"X_WO_{entry['role']}"][0])
        meshes[entry["name"]] = mesh
    return meshes


def _gap_and_depth(a: trimesh.Trimesh, b: trimesh.Trimesh) -> tuple[float, float]:
    """Closest distance and deepest penetration between two meshes, from points on both surfaces."""
    gap, depth = np.inf, 0.0
    for one, other in ((a, b), (b, a)):
        points = np.vstack([one.vertices, trimesh.sample.sample_surface(one, SURFACE_POINTS, seed=1)[0]])
        near = np.all((points > other.bounds[0] - 0.005) & (points < other.bounds[1] + 0.005), axis=1)
        if near.any():
            signed = trimesh.proximity.signed_distance(other, points[near])  # trimesh: positive inside
            gap = min(gap, float(np.maximum(-signed, 0).min()))
            depth = max(depth, float(signed.max()))
    return gap, depth


def _tilt_deg(mesh_pose: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(mesh_pose[2, 2], -1, 1))))


def test_settled_arrangement_is_physical(clutter):
    out, summary = clutter
    meshes = _posed_meshes(out)
    assert len(meshes) == 5
    for name, mesh in meshes.items():
        assert mesh.bounds[0, 2] >= -0.002, f"{name} is below the table"
    pairs = {}
    for a, b in itertools.combinations(meshes, 2):
        if np.all(meshes[a].bounds[0] < meshes[b].bounds[1] + 0.005) and np.all(
            meshes[b].bounds[0] < meshes[a].bounds[1] + 0.005
        ):
            pairs[(a, b)] = _gap_and_depth(meshes[a], meshes[b])
    for (a, b), (_, depth) in pairs.items():
        assert depth <= 0.003, f"{a} and {b} overlap by {depth * 1000:.1f} mm"
    assert any(gap <= 0.002 for gap, _ in pairs.values()), "no two objects touch"
    # What the ground truth says touches does touch, measured here on the meshes.
    for entry in _truth(out)["objects"]:
        for other in entry["touches"]:
            key = (entry["name"], other) if (entry["name"], other) in pairs else (other, entry["name"])
            assert pairs[key][0] <= 0.002
    assert 0.0 < summary["settle_s"] < 6.0


def test_each_situation_is_there(clutter):
    out, _ = clutter
    poses = np.load(out / "gt" / "clutter_000" / "poses.npz")
    X_TabW = invert(poses["X_WTab"])
    meshes = _posed_meshes(out)
    by_tag = {}
    for entry in _truth(out)["objects"]:
        X_TabO = X_TabW @ poses[f"X_WO_{entry['role']}"][0]
        np.testing.assert_allclose(X_TabO, entry["X_TabO"], atol=1e-5)
        by_tag.setdefault(entry["tag"], []).append((entry, _tilt_deg(X_TabO)))
    assert set(by_tag) >= {"touching", "leaning", "stacked", "lying"}
    for entry, tilt in by_tag["leaning"]:
        assert 10.0 <= tilt <= 80.0
        gap, _ = _gap_and_depth(meshes[entry["name"]], meshes[entry["on"]])
        assert gap <= 0.002, "a leaning object touches what it leans on"
        assert meshes[entry["on"]].bounds[1, 2] > meshes[entry["name"]].bounds[1, 2], (
            "it leans on a taller one"
        )
    for _, tilt in by_tag["lying"]:
        assert abs(tilt - 90.0) <= 15.0
    for entry, _ in by_tag["stacked"]:
        assert meshes[entry["name"]].bounds[0, 2] >= 0.01
        assert entry["on"] != "table"
    assert len(by_tag["touching"]) >= 2


def test_masks_hold_every_object(clutter):
    out, _ = clutter
    info = json.loads((out / "gt" / "clutter_000" / "info.json").read_text())
    assert info["frames"] == 10 and info["rgb_size"] == [128, 96]
    named = {info["objects"]["source"], info["objects"]["target"], *info["distractors"].values()}
    assert named == {e["name"] for e in _truth(out)["objects"]}
    for sub, size in (("masks", (48, 64)), ("masks_rgb", (96, 128))):
        for i in (0, 9):
            mask = cv2.imread(str(out / "gt" / "clutter_000" / sub / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert mask.shape == size
            for entry in _truth(out)["objects"]:
                assert np.count_nonzero(mask == entry["instance"]) > 0, (
                    f"{entry['name']} missing in {sub} {i}"
                )


def test_manifest_prompts_contain_their_objects(clutter):
    out, summary = clutter
    manifest = load_manifest(out)
    assert [c.id for c in manifest.demos] == ["clutter_000"]
    truth = {e["name"]: e for e in _truth(out)["objects"]}
    assert truth[summary["source"]]["tag"] in ("leaning", "lying"), "the hard case is the default"
    mask = cv2.imread(str(out / "gt" / "clutter_000" / "masks_rgb" / "000000.png"), cv2.IMREAD_UNCHANGED)
    for role, instance in (("source", 2), ("target", 3)):
        spec = manifest.objects[role]
        assert spec.mesh.is_file() and spec.units == "m"
        assert truth[spec.name]["instance"] == instance
        rows, cols = np.nonzero(mask == instance)
        x0, y0, x1, y1 = spec.prompt["box"]
        assert x0 <= cols.min() and cols.max() < x1 and y0 <= rows.min() and rows.max() < y1
        assert (x1 - x0) * (y1 - y0) < 0.5 * mask.size, "a box that points at one object, not at the table"
        assert np.allclose(
            trimesh.load(spec.mesh).vertices, trimesh.load(out / "gt" / truth[spec.name]["mesh"]).vertices
        )


def test_arrangement_is_deterministic_and_other_mixes_settle():
    config = ClutterConfig(seed=4, objects=6, **TINY)
    first, again = arrange(config), arrange(config)
    assert [pl.name for pl in first.placements] == [pl.name for pl in again.placements]
    for a, b in zip(first.placements, again.placements, strict=True):
        np.testing.assert_allclose(a.X_TabO, b.X_TabO, atol=1e-9)
    assert len(first.placements) == 6  # one spare: the stack gets a base of its own
    lying = arrange(ClutterConfig(seed=1, objects=3, arrangements=("lying",), **TINY))
    assert sorted(pl.tag for pl in lying.placements) == ["lying", "upright", "upright"]
    assert minimum_objects(("touching", "leaning", "stacked", "lying")) == 5
    with pytest.raises(ValueError, match="need 5"):
        ClutterConfig(objects=4)


def test_phone_realism_and_cli(tmp_path):
    from typer.testing import CliRunner

    from spot_pipeline.cli import app

    out = tmp_path / "cli"
    args = ["synth", "clutter", "--out", str(out), "--seed", "2", "--format", "r3d", "--rgb-size", "128x96"]
    args += ["--depth-size", "64x48", "--fps", "5", "--duration", "1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    manifest = load_manifest(out)
    assert [c.format for c in manifest.demos] == ["record3d"]
    info = json.loads((out / "gt" / "clutter_000.r3d" / "info.json").read_text())
    assert info["realism"] == "phone" and info["frames"] == 5
