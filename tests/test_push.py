"""The push that finishes a motion the hand cannot follow: when a motion is one, and where the fingers go."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import make_pose, transform_points
from spot_pipeline.sim.grasp import FINGER_Z
from spot_pipeline.sim.push import PushConfig, planar_rest, push_poses, supported


def _turned(deg: float, t) -> np.ndarray:
    return make_pose(Rotation.from_rotvec([0.0, 0.0, np.radians(deg)]).as_matrix(), t)


@pytest.mark.parametrize(
    ("goal", "pushed"),
    [
        (_turned(5.0, [0.08, 0.0, 0.105]), True),  # level, a little lower, barely turned
        (_turned(0.0, [0.08, 0.0, 0.13]), False),  # rises 3 cm: a lift, not a push
        (_turned(0.0, [0.02, 0.0, 0.11]), False),  # sinks 1 cm over 2: a placing, not a push
        (_turned(20.0, [0.08, 0.0, 0.1]), False),  # turns 20°
        (_turned(0.0, [0.003, 0.0, 0.1]), False),  # 3 mm: nothing left to push
    ],
)
def test_only_a_level_motion_without_a_turn_is_pushed(goal, pushed):
    start = make_pose(t=[0.0, 0.0, 0.1])
    shift = planar_rest(start, goal, PushConfig())
    assert (shift is not None) == pushed
    if pushed:
        np.testing.assert_allclose(shift, [0.08, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("pitch_deg", [0.0, 40.0])
def test_the_fingertips_push_the_back_edge_along_the_motion(pitch_deg):
    config = PushConfig()
    plate = trimesh.creation.box(extents=[0.2, 0.2, 0.016])
    X_WS = _turned(30.0, [0.5, 0.1, 0.12])
    vertices_W = transform_points(X_WS, np.asarray(plate.vertices))
    shift = np.array([-0.06, 0.03, 0.0])
    along = shift / np.linalg.norm(shift)
    above, start, end = push_poses(vertices_W, shift, config, np.radians(pitch_deg), np.radians(90.0))

    def tip(X_WE):
        return X_WE[:3, 3] + X_WE[:3, 2] * FINGER_Z[1]

    rear = (vertices_W @ along).min()
    assert tip(start) @ along == pytest.approx(rear - config.back_off_m)
    assert tip(end) @ along == pytest.approx(rear + np.linalg.norm(shift))
    assert tip(start)[2] == pytest.approx(0.12)  # level with the middle of the edge
    np.testing.assert_allclose(above[:3, 3] - start[:3, 3], [0.0, 0.0, config.clear_m], atol=1e-12)
    # Pointing along the push, tipped down by the pitch; the same hold from start to end.
    assert np.degrees(np.arccos(min(start[:3, 2] @ along, 1.0))) == pytest.approx(pitch_deg, abs=1e-4)
    assert start[2, 2] <= 1e-12
    np.testing.assert_allclose(start[:3, :3], end[:3, :3])
    np.testing.assert_allclose(start[:3, :3].T @ start[:3, :3], np.eye(3), atol=1e-12)


def test_a_source_is_let_go_only_where_the_target_holds_it_up():
    config = PushConfig()
    shelf = trimesh.creation.box(extents=[0.2, 0.3, 0.1])  # top at z = 0.05, its edge at x = 0.1
    points, _ = trimesh.sample.sample_surface_even(shelf, 20000, seed=0)
    plate = np.asarray(trimesh.creation.box(extents=[0.2, 0.2, 0.016]).vertices)
    up = np.array([0.0, 0.0, 1.0])
    into = np.array([-1.0, 0.0, 0.0])  # pushed from +x, over the edge, onto the shelf

    def let_go(x: float, hover: float = 0.002) -> bool:
        centre = np.array([x, 0.0, 0.05 + 0.008 + hover])
        return supported(plate + centre, centre, into, points, up, config)

    assert let_go(0.0) and let_go(0.08)  # its centre well over the shelf
    assert not let_go(0.095)  # its centre a few mm from the edge: it would tip off
    assert not let_go(0.14)  # its centre past the edge
    assert not let_go(0.0, hover=0.03)  # held 3 cm above: it would fall
