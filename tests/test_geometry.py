"""Property tests of the SE(3) toolkit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from spot_pipeline import geometry as g

unit = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1)
translations = st.tuples(*[st.floats(-5.0, 5.0, allow_nan=False)] * 3)


def pose(q, t) -> np.ndarray:
    q = np.array(q) / np.linalg.norm(q)
    return g.pose_from_quat(q, np.array(t))


@settings(max_examples=60, deadline=None)
@given(quats, translations)
def test_invert_is_inverse(q, t):
    X = pose(q, t)
    assert np.allclose(g.compose(X, g.invert(X)), np.eye(4), atol=1e-9)
    assert g.is_rigid(g.invert(X))


@settings(max_examples=60, deadline=None)
@given(quats, translations, quats, translations)
def test_compose_matches_point_mapping(q1, t1, q2, t2):
    X_AB, X_BC = pose(q1, t1), pose(q2, t2)
    p_C = np.array([[0.1, -0.2, 0.3], [1.0, 2.0, -1.0]])
    direct = g.transform_points(g.compose(X_AB, X_BC), p_C)
    chained = g.transform_points(X_AB, g.transform_points(X_BC, p_C))
    assert np.allclose(direct, chained, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(quats, translations)
def test_quaternion_round_trip_scalar_last(q, t):
    X = pose(q, t)
    q_out, t_out = g.pose_to_quat(X)
    assert q_out[3] >= 0
    assert np.allclose(g.pose_from_quat(q_out, t_out), X, atol=1e-9)
    # scalar-last, as scipy: the identity is (0, 0, 0, 1)
    assert np.allclose(g.pose_to_quat(np.eye(4))[0], [0, 0, 0, 1])


@settings(max_examples=60, deadline=None)
@given(quats)
def test_6d_round_trip(q):
    R = Rotation.from_quat(np.array(q) / np.linalg.norm(q)).as_matrix()
    d6 = g.rotation_to_6d(R)
    assert d6.shape == (6,)
    assert np.allclose(g.rotation_from_6d(d6), R, atol=1e-9)


def test_6d_projects_noisy_input_to_rotation():
    rng = np.random.default_rng(0)
    d6 = rng.normal(size=(10, 6))
    R = g.rotation_from_6d(d6)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)


@settings(max_examples=60, deadline=None)
@given(
    quats, st.floats(0.0, np.pi - 1e-3), st.tuples(unit, unit, unit).filter(lambda a: np.linalg.norm(a) > 0.1)
)
def test_geodesic_distance_equals_applied_angle(q, angle, axis):
    R = Rotation.from_quat(np.array(q) / np.linalg.norm(q)).as_matrix()
    delta = Rotation.from_rotvec(np.array(axis) / np.linalg.norm(axis) * angle).as_matrix()
    assert np.isclose(g.rotation_distance(R, R @ delta), angle, atol=1e-6)
    assert np.isclose(g.rotation_distance(R @ delta, R), angle, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(quats, translations, quats, translations, st.floats(0.0, 1.0))
def test_interpolation_splits_the_geodesic(q1, t1, q2, t2, alpha):
    X_a, X_b = pose(q1, t1), pose(q2, t2)
    X_m = g.interpolate(X_a, X_b, alpha)
    total = g.rotation_distance(X_a[:3, :3], X_b[:3, :3])
    assert np.isclose(g.rotation_distance(X_a[:3, :3], X_m[:3, :3]), alpha * total, atol=1e-6)
    assert np.allclose(X_m[:3, 3], (1 - alpha) * X_a[:3, 3] + alpha * X_b[:3, 3])
    assert np.allclose(g.interpolate(X_a, X_b, 0.0), X_a, atol=1e-9)
    assert np.allclose(g.interpolate(X_a, X_b, 1.0), X_b, atol=1e-9)


def test_interpolate_trajectory_hits_samples_and_midpoints():
    times = np.array([0.0, 1.0, 2.0])
    poses = np.stack(
        [g.make_pose(Rotation.from_rotvec([0, 0, a]).as_matrix(), [a, 0, 0]) for a in (0.0, 0.5, 1.0)]
    )
    out = g.interpolate_trajectory(times, poses, np.array([0.0, 0.5, 2.0, 3.0]))
    assert np.allclose(out[0], poses[0]) and np.allclose(out[2], poses[2])
    assert np.isclose(g.rotation_distance(np.eye(3), out[1, :3, :3]), 0.25)
    assert np.allclose(out[3], poses[2])  # clamped past the end


def test_arkit_to_opencv_camera_axes():
    # An ARKit camera at the origin looks down its -z; a point 2 m in front of it (world -z)
    # must have OpenCV camera depth +2 and a point above it (world +y) a negative image y.
    X_WC_gl = np.eye(4)
    X_WC_cv = g.camera_gl_to_cv(X_WC_gl)
    X_CW = g.invert(X_WC_cv)
    ahead, above = g.transform_points(X_CW, np.array([[0, 0, -2.0], [0, 1.0, -2.0]]))
    assert np.allclose(ahead, [0, 0, 2.0])
    assert above[1] < 0 and above[2] == 2.0
    assert np.allclose(g.camera_cv_to_gl(X_WC_cv), X_WC_gl)


@settings(max_examples=30, deadline=None)
@given(quats, translations)
def test_camera_conversion_keeps_the_optical_centre(q, t):
    X = pose(q, t)
    assert np.allclose(g.camera_gl_to_cv(X)[:3, 3], X[:3, 3])
    assert np.allclose(g.camera_cv_to_gl(g.camera_gl_to_cv(X)), X)


def test_batched_inverse():
    rng = np.random.default_rng(3)
    X = g.pose_from_quat(rng.normal(size=(7, 4)), rng.normal(size=(7, 3)))
    assert np.allclose(g.compose(X, g.invert(X)), np.eye(4), atol=1e-9)
