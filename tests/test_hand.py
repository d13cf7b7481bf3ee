"""The grasping hand on the four tasks' sources: it touches them, wraps them and stays out of them."""

from __future__ import annotations

import colorsys

import numpy as np
import open3d as o3d
import pytest
import trimesh

from spot_pipeline.synth.hand import build_hand, grasp_hand_mesh
from spot_pipeline.synth.tasks import TASKS, task_objects

GRASP_POINT = np.array([0.05, 0.0, 0.0])  # the tasks put the grasp point 5 cm ahead of the hand frame


def _signed_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact signed distance to the mesh, positive outside (five rays vote on the sign)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    query = o3d.core.Tensor(np.asarray(points, np.float32))
    return scene.compute_signed_distance(query, nsamples=5).numpy().astype(np.float64)


@pytest.fixture(scope="module")
def hands() -> dict:
    """Each task's hand (seed 0) and its source posed in the hand frame."""
    out = {}
    for name, task in TASKS.items():
        source, _ = task_objects(task)
        X_SH = task.grasp(source).X_SH
        in_hand = source.mesh.copy()
        in_hand.apply_transform(np.linalg.inv(X_SH))
        out[name] = (build_hand(source.mesh, X_SH, seed=0), in_hand)
    return out


@pytest.mark.parametrize("task", list(TASKS))
def test_hand_stays_out_of_the_source(hands, task):
    hand, source = hands[task]
    samples, _ = trimesh.sample.sample_surface(hand.mesh, 20000, seed=1)
    depth = -_signed_distance(source, np.vstack([hand.mesh.vertices, samples])).min()
    assert depth <= 0.003


@pytest.mark.parametrize("task", list(TASKS))
def test_fingertips_wrap_the_source(hands, task):
    hand, source = hands[task]
    tips = np.array(list(hand.tips.values()))
    # The fingertip's skin: the end of the last phalanx's axis less its radius.
    gaps = _signed_distance(source, tips) - hand.shape.radii[:, -1]
    assert (gaps <= 0.015).sum() >= 3
    assert gaps.min() >= -0.003


@pytest.mark.parametrize("task", list(TASKS))
def test_forearm_leaves_backwards_and_up(hands, task):
    hand, source = hands[task]
    end = hand.forearm_end
    assert np.linalg.norm(end - GRASP_POINT) >= 0.2
    assert end[0] <= GRASP_POINT[0] - 0.2 and end[2] >= 0.05
    assert _signed_distance(source, hand.mesh.vertices[~hand.skin]).min() >= 0.05  # the sleeve is clear


def _hue_saturation_value(rgb: np.ndarray) -> np.ndarray:
    return np.array([colorsys.rgb_to_hsv(*c) for c in rgb / 255.0])


@pytest.mark.parametrize("task", list(TASKS))
def test_skin_coloured_hand_and_cloth_sleeve(hands, task):
    hand, _ = hands[task]
    colours = np.asarray(hand.mesh.visual.vertex_colors)
    assert colours.dtype == np.uint8 and colours.shape == (len(hand.mesh.vertices), 4)
    near = np.linalg.norm(hand.mesh.vertices - GRASP_POINT, axis=1) < 0.15
    assert hand.skin[near].all()  # palm and digits are skin; the sleeve is far back on the forearm
    hsv = _hue_saturation_value(colours[hand.skin, :3].astype(float))
    assert np.all((hsv[:, 0] >= 0.0) & (hsv[:, 0] <= 40 / 360))  # orange-red hues
    assert np.all((hsv[:, 1] >= 0.2) & (hsv[:, 1] <= 0.6))
    assert np.all(hsv[:, 2] >= 0.55)
    assert 1.0 < colours[hand.skin, 0].std() < 20.0  # varies a little from vertex to vertex
    sleeve = colours[~hand.skin, :3].astype(float).mean(axis=0)
    assert np.abs(sleeve - colours[hand.skin, :3].mean(axis=0)).max() > 40


def test_same_seed_same_hand_other_seed_other_hand():
    task = TASKS["mug-on-coaster"]
    source, _ = task_objects(task)
    X_SH = task.grasp(source).X_SH
    a, b = grasp_hand_mesh(source.mesh, X_SH, seed=3), grasp_hand_mesh(source.mesh, X_SH, seed=3)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.visual.vertex_colors, b.visual.vertex_colors)
    c = grasp_hand_mesh(source.mesh, X_SH, seed=4)
    assert len(c.vertices) != len(a.vertices) or not np.allclose(c.vertices, a.vertices)


def test_free_hand_without_a_source():
    hand = build_hand(None, seed=0)
    tips = np.array(list(hand.tips.values()))
    assert np.all(tips[:, 0] > 0.08)  # fingers along +x, as the old hand's
    assert hand.forearm_end[0] < -0.2
    assert grasp_hand_mesh(None).visual.kind == "vertex"
