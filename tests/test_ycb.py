"""YCB objects as task objects (metric, framed, watertight, coloured) and the pick and place between two."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from spot_pipeline.geometry import transform_points
from spot_pipeline.synth.tasks import TASKS, plan_demo, task_objects, task_spec
from spot_pipeline.synth.ycb import load_ycb, revolution_error, ycb_kind, ycb_names


@pytest.fixture(scope="module")
def models() -> dict:
    return {name: load_ycb(name) for name in ycb_names()}


def test_every_object_is_metric_watertight_and_stands_on_its_frame(models):
    assert len(models) == 78
    for name, model in models.items():
        mesh = model.mesh
        lo, hi = mesh.bounds
        assert np.all(mesh.extents >= 0.01) and np.all(mesh.extents <= 0.40), name
        assert abs(lo[2]) < 1e-9, name  # the base on the table plane
        assert np.abs((lo[:2] + hi[:2]) / 2).max() < 1e-9, name  # the footprint centred on the axis
        assert mesh.extents[0] >= mesh.extents[1] - 1e-9, name  # the footprint's long side along x
        assert mesh.is_watertight and mesh.volume > 0, name
        assert model.dims["height"] == pytest.approx(hi[2])
        assert model.points["top"][2] <= hi[2] + 1e-9


def test_sizes_match_the_real_objects(models):
    can, box, bowl = models["002_master_chef_can"], models["003_cracker_box"], models["024_bowl"]
    # YCB's published sizes: can 10.2 cm across, 14.0 cm tall; box 16 × 6 × 21 cm; bowl 16 × 5.5 cm.
    np.testing.assert_allclose(can.mesh.extents, [0.102, 0.102, 0.140], atol=0.004)
    np.testing.assert_allclose(box.mesh.extents, [0.16, 0.06, 0.21], atol=0.013)  # the scan bulges
    np.testing.assert_allclose(bowl.mesh.extents, [0.16, 0.16, 0.055], atol=0.004)
    np.testing.assert_allclose(models["005_tomato_soup_can"].mesh.extents, [0.067, 0.067, 0.101], atol=0.003)


def test_symmetry_about_z_is_measured(models):
    for name in ("002_master_chef_can", "005_tomato_soup_can", "024_bowl", "029_plate"):
        assert models[name].symmetric_about_z, name
        assert revolution_error(models[name].mesh) < 0.01
    for name in ("003_cracker_box", "006_mustard_bottle", "025_mug", "011_banana"):
        assert not models[name].symmetric_about_z, name
        assert revolution_error(models[name].mesh) > 0.03


def test_colours_are_patterned_and_match_the_albedo(models):
    for name, model in models.items():
        rgb = model.mesh.visual.vertex_colors[:, :3] / 255.0
        off = np.abs(rgb - np.median(rgb, axis=0)).max(axis=1) > 0.08
        assert off.mean() > 0.02, name  # not one flat colour
        np.testing.assert_allclose(rgb, np.clip(model.albedo(model.mesh.vertices), 0, 1), atol=1 / 255 + 1e-9)
    # Printed packages carry text: small dark marks on their labels.
    for name in ("003_cracker_box", "005_tomato_soup_can"):
        points, _ = trimesh.sample.sample_surface(models[name].mesh, 20000, seed=0)
        assert (models[name].albedo(points).mean(axis=1) < 0.2).mean() > 0.005, name
    assert ycb_kind("005_tomato_soup_can") == "can" and models["005_tomato_soup_can"].material.specular > 0.5
    assert models["003_cracker_box"].material.specular == 0.0


def test_task_names():
    assert task_spec("mug-on-coaster") is TASKS["mug-on-coaster"]
    full = task_spec("ycb:005_tomato_soup_can,024_bowl")
    assert full.name == "place-tomato_soup_can-on-bowl"
    assert (full.source, full.target) == ("005_tomato_soup_can", "024_bowl")
    assert full.description == "put the tomato soup can in the bowl"
    for alias in ("ycb:tomato_soup_can,bowl", "ycb:005,024", "place-tomato_soup_can-on-bowl"):
        assert task_spec(alias).name == full.name
    assert task_spec("ycb:a_cups,cracker_box").name == "place-a_cups-on-cracker_box"
    for bad, message in [
        ("juggling", "unknown task"),
        ("ycb:bowl", "expected ycb:SOURCE,TARGET"),
        ("ycb:tomato_can,bowl", "did you mean"),
        ("ycb:cups,bowl", "ambiguous"),
        ("ycb:bowl,024_bowl", "two different"),
    ]:
        with pytest.raises(ValueError, match=message):
            task_spec(bad)


def _penetration(points: np.ndarray, target: trimesh.Trimesh, surface: cKDTree) -> float:
    """How deep (m) the deepest of `points` lies inside the target (0 when none is inside)."""
    inside = target.contains(points)
    return float(surface.query(points[inside])[0].max()) if inside.any() else 0.0


@pytest.mark.parametrize(
    "name",
    ["ycb:tomato_soup_can,bowl", "ycb:tuna_fish_can,cracker_box", "ycb:strawberry,mug", "ycb:banana,plate"],
)
def test_pick_and_place_puts_the_source_on_the_target(name):
    task = task_spec(name)
    src, tgt = task_objects(task)
    motion = plan_demo(task, src, tgt, np.random.default_rng(3), fps=15.0)
    samples, _ = trimesh.sample.sample_surface(src.mesh, 3000, seed=0)
    target_surface = cKDTree(trimesh.sample.sample_surface(tgt.mesh, 60000, seed=1)[0])

    final = motion.X_TS[-1]
    placed = transform_points(final, samples)
    assert np.degrees(np.arccos(np.clip(final[2, 2], -1, 1))) < 1.0  # upright
    assert target_surface.query(placed)[0].min() < 0.005  # resting on the target ...
    assert _penetration(placed, tgt.mesh, target_surface) < 0.003  # ... not in it
    assert np.all(np.abs(final[:2, 3]) <= [tgt.dims["half_x"], tgt.dims["half_y"]])  # over its footprint
    assert final[2, 3] > 0.001  # held up by the target, not the table
    if "bowl" in name:
        assert final[2, 3] < 0.01  # in the bowl, on its floor

    # Never through the target on the way; off the table and over the target's top while carried.
    for i in range(motion.grasp_frame, len(motion.times), 3):
        assert _penetration(transform_points(motion.X_TS[i], samples), tgt.mesh, target_surface) < 0.003, i
    a, b = motion.segments["carry"]
    lowest = [transform_points(motion.X_TS[i], src.mesh.vertices)[:, 2].min() for i in range(a, b + 1)]
    assert min(lowest) > 0.05
    assert lowest[-1] > tgt.mesh.bounds[1, 2] + 0.02
    assert motion.X_TS[0][2, 3] == pytest.approx(0.0, abs=1e-9)  # it started on the table


def test_cli_rejects_a_bad_object_in_one_line(monkeypatch, capsys, tmp_path):
    from spot_pipeline import cli

    argv = ["spot-pipeline", "synth", "ycb", "--objects", "005_tomato_soup_can,bowll", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "unknown YCB object 'bowll'" in lines[0] and "024_bowl" in lines[0]
    assert not any(tmp_path.iterdir())
