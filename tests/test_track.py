"""Track: render-and-compare registration and tracking, the baselines, metrics and the renderer,
against the synthetic ground truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline import runner
from spot_pipeline.camera import look_at
from spot_pipeline.capture import Capture
from spot_pipeline.geometry import invert, make_pose, pose_from_quat
from spot_pipeline.metrics import add, add_s, auc, mask_iou
from spot_pipeline.render import MeshRenderer, crop_intrinsics, square_box
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.tracking.carry import let_go_index
from spot_pipeline.tracking.config import TrackConfig, for_role
from spot_pipeline.tracking.model import Observation, TrackedObject
from spot_pipeline.tracking.reference import Reference
from spot_pipeline.tracking.refine import refine
from spot_pipeline.tracking.register import RegisterConfig, _best_flip, _masked, register, standing_rotations
from spot_pipeline.tracking.score import confidence, score_poses
from spot_pipeline.tracking.spin import best_spin, spun, turn_gain
from spot_pipeline.tracking.tracker import ObjectTracker
from stages.track import POSE_COLUMNS, load_masks

INSTANCE = {"source": 2, "target": 3}
SMALL = dict(realism="none", objects="mesh", rgb_size=(320, 240), depth_size=(160, 120), fps=10.0)


def _track(folder: Path, method: str = "render-compare") -> Path:
    plan = runner.make_plan(folder, overrides={"track": {"method": method}}, until="track")
    outcomes = runner.run_plan(plan)
    assert all(o.error is None for o in outcomes), [str(o.error) for o in outcomes]
    node = next(n for n in plan.nodes if n.stage.name == "track")
    return plan.cache.entry_dir("track", node.key) / "out"


@pytest.fixture(scope="module")
def mug_demo(tmp_path_factory) -> Path:
    """One mug-on-coaster demo (hand, handheld phone, sensor noise), meshes given, small and at 10 fps."""
    folder = tmp_path_factory.mktemp("track")
    generate(SynthConfig("mug-on-coaster", demos=1, seed=4, **SMALL), folder)
    return folder


@pytest.fixture(scope="module")
def tracked(mug_demo) -> Path:
    """The render-and-compare track of the demo."""
    return _track(mug_demo)


def _poses(table: dict, role: str, prefix: str = "") -> np.ndarray:
    rows = np.array(table["role"]) == role
    order = np.argsort(np.array(table["frame_index"])[rows])
    q = np.stack([np.array(table[prefix + c])[rows][order] for c in ("qx", "qy", "qz", "qw")], axis=1)
    t = np.stack([np.array(table[prefix + c])[rows][order] for c in ("tx", "ty", "tz")], axis=1)
    return np.stack([pose_from_quat(a, b) for a, b in zip(q, t, strict=True)])


def _capture(folder: Path) -> Capture:
    plan = runner.make_plan(folder, until="ingest")
    node = next(n for n in plan.nodes if n.subject == "demo_000")
    return Capture(plan.cache.entry_dir("ingest", node.key) / "out")


def _objects(folder: Path) -> dict[str, TrackedObject]:
    names = json.loads((folder / "gt" / "demo_000" / "info.json").read_text())["objects"]
    return {
        r: TrackedObject(n, trimesh.load(folder / "gt" / "meshes" / f"{n}.ply")) for r, n in names.items()
    }


def _layered(layers: np.ndarray, colours: list[list[int]], K: np.ndarray) -> Observation:
    """The observation of rendered depth layers (L, H, W; 0 = nothing) of one colour each: per pixel the
    nearest layer's depth and colour (no depth where no layer is)."""
    nearest = np.where(layers > 0, layers, np.inf)
    rgb = np.array(colours, np.uint8)[nearest.argmin(axis=0)]
    depth = nearest.min(axis=0)
    return Observation(np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), K, rgb)


def test_tracks_match_ground_truth(mug_demo, tracked):
    table = pq.read_table(tracked / "tracks.parquet")
    expected = ["frame_index", "timestamp", "role", "object", *POSE_COLUMNS, *("w" + c for c in POSE_COLUMNS)]
    assert table.column_names == [*expected, "confidence", "status", "carried"]
    assert str(table.schema.field("frame_index").type) == "int32"
    assert str(table.schema.field("carried").type) == "bool"
    data = table.to_pydict()
    assert set(data["status"]) <= {"tracked", "lost", "reinit"}
    truth = np.load(mug_demo / "gt" / "demo_000" / "poses.npz")
    cameras = truth["X_WC_reported"]
    for role, obj in _objects(mug_demo).items():
        X_CO, X_WO = _poses(data, role), _poses(data, role, "w")
        np.testing.assert_allclose(X_WO, cameras @ X_CO, atol=1e-6)  # world = the capture's camera · camera
        errors = add_s(X_CO, truth[f"X_CO_{role}"], obj.samples_O)
        assert errors[0] < 0.1 * obj.diameter  # registration from the segment mask
        assert auc(errors) > 93.0, (role, auc(errors))
        if role == "source":  # the handle fixes the mug's turn: ADD, not only ADD-S
            assert auc(add(X_CO, truth["X_CO_source"], obj.samples_O)) > 85.0


def test_rendered_masks_match_ground_truth(mug_demo, tracked):
    for role, obj in _objects(mug_demo).items():
        masks = load_masks(tracked / "masks" / f"{obj.name}.npz")
        assert masks.shape[1:] == (120, 160)
        ious = []
        for i in range(0, len(masks), 5):
            labels = cv2.imread(
                str(mug_demo / "gt" / "demo_000" / "masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED
            )
            if (labels == INSTANCE[role]).sum() > 50:
                # The rendered mask is the whole object; the true one only what is not hidden.
                visible = masks[i] & ~np.isin(labels, [INSTANCE[r] for r in INSTANCE if r != role] + [4])
                ious.append(mask_iou(visible, labels == INSTANCE[role]))
        assert np.median(ious) > 0.75, ious


def test_render_compare_beats_the_baselines(mug_demo, tracked):
    truth = np.load(mug_demo / "gt" / "demo_000" / "poses.npz")
    obj = _objects(mug_demo)["source"]
    scores = {}
    for method, entry in (
        ("render-compare", tracked),
        ("icp", _track(mug_demo, "icp")),
        ("point-tracking", _track(mug_demo, "point-tracking")),
    ):
        X_CO = _poses(pq.read_table(entry / "tracks.parquet").to_pydict(), "source")
        scores[method] = auc(add_s(X_CO, truth["X_CO_source"], obj.samples_O))
        report = json.loads((entry / "track.json").read_text())
        assert report["method"] == method and report["objects"]["source"]["tracking_fps"] > 0
    assert scores["render-compare"] > scores["icp"] and scores["render-compare"] > scores["point-tracking"], (
        scores
    )


def test_registration_from_true_mask(mug_demo):
    frame = _capture(mug_demo).frame(0)
    truth = np.load(mug_demo / "gt" / "demo_000" / "poses.npz")
    labels = cv2.imread(str(mug_demo / "gt" / "demo_000" / "masks" / "000000.png"), cv2.IMREAD_UNCHANGED)
    for role, obj in _objects(mug_demo).items():
        found = register(Observation(frame.depth, frame.K, frame.rgb, labels == INSTANCE[role]), obj)
        assert add_s(found.X_CO, truth[f"X_CO_{role}"][0], obj.samples_O)[0] < 0.05 * obj.diameter
        assert found.hypotheses >= 42 * 12


def test_tracking_recovers_after_the_phone_looks_away(tmp_path):
    generate(SynthConfig("mug-on-coaster", demos=1, seed=2, look_away=(0.3, 8), **SMALL), tmp_path)
    data = pq.read_table(_track(tmp_path) / "tracks.parquet").to_pydict()
    truth = np.load(tmp_path / "gt" / "demo_000" / "poses.npz")
    obj = _objects(tmp_path)["source"]
    errors = add_s(_poses(data, "source"), truth["X_CO_source"], obj.samples_O)
    status = np.array(data["status"])[np.array(data["role"]) == "source"]
    hidden = [
        i
        for i in range(len(errors))
        if not (
            cv2.imread(str(tmp_path / "gt" / "demo_000" / "masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            == 2
        ).any()
    ]
    assert len(hidden) >= 6 and (status[hidden] == "lost").mean() > 0.5  # it knows it cannot see the mug
    back = hidden[-1] + 1
    assert np.all(errors[back + 5 : back + 15] < 0.01), errors[back : back + 15]
    assert "reinit" in status[back : back + 6]


def test_metrics_against_known_poses():
    rng = np.random.default_rng(0)
    angle = rng.uniform(0, 2 * np.pi, 4000)
    ring = np.stack([0.05 * np.cos(angle), 0.05 * np.sin(angle), rng.uniform(0, 0.1, 4000)], axis=1)
    shifted = make_pose(t=[0.01, 0, 0])
    assert add(shifted, np.eye(4), ring)[0] == pytest.approx(0.01)
    turned = make_pose(cv2.Rodrigues(np.array([0, 0, 0.7]))[0])
    assert add(turned, np.eye(4), ring)[0] > 0.03  # a turned cylinder is far by ADD …
    assert add_s(turned, np.eye(4), ring)[0] < 0.002  # … and right by ADD-S
    assert auc(np.full(10, 0.02)) == pytest.approx(80.0, abs=0.2)
    assert auc(np.zeros(5)) == pytest.approx(100.0, abs=0.2) and auc(np.full(3, 0.2)) == 0.0


def test_batched_and_cropped_renders_agree():
    mesh = trimesh.creation.box((0.1, 0.06, 0.04))
    renderer = MeshRenderer(mesh)
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    poses = np.stack(
        [make_pose(cv2.Rodrigues(np.array([0.3 * k, 0.2, 0.1]))[0], [0.01 * k, 0, 0.5]) for k in range(3)]
    )
    batch = renderer.render(K, poses, (160, 120)).depth
    for k in range(3):
        np.testing.assert_allclose(batch[k], renderer.depth(K, poses[k], (160, 120)), atol=1e-6)
    # A crop of the image at its own pixel size is the same pixels of the full render.
    crop = renderer.render(crop_intrinsics(K, (40, 30, 120, 90), (80, 60)), poses[:1], (80, 60)).depth[0]
    np.testing.assert_allclose(crop, batch[0][30:90, 40:120], atol=1e-5)
    assert (batch[0] > 0).sum() > 500


def test_a_tracked_object_in_front_hides_instead_of_misleading():
    """Another tracked object 1 cm in front (a vase around a plant's pot) is occlusion, not misfit."""
    obj = TrackedObject("box", trimesh.creation.box((0.08, 0.08, 0.08)))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    X_CO = make_pose(cv2.Rodrigues(np.array([0.4, 0.3, 0.0]))[0], [0.0, 0.0, 0.5])
    depth = obj.render_in_image(K, X_CO, (160, 120))
    wall = np.where(depth > 0, depth - 0.01, 0.0).astype(np.float32)
    wall[:, 80:] = 0.0  # the wall hides the left half of the box
    observed = np.where(wall > 0, wall, depth).astype(np.float32)
    blind = Observation(observed, K)
    aware = Observation(observed, K, occluder=wall)
    fit_blind, visible_blind, _ = confidence(blind, obj, X_CO)
    fit_aware, visible_aware, _ = confidence(aware, obj, X_CO)
    assert fit_aware > 0.95 and visible_aware < 0.65  # only the unhidden half is judged, and it fits
    assert fit_blind < 0.75 and visible_blind > 0.95
    start = make_pose(cv2.Rodrigues(np.array([0.4, 0.35, 0.05]))[0], [0.006, -0.004, 0.505])
    error = {
        o is aware: add(refine(o, obj, start).X_CO[None], X_CO[None], obj.samples_O)[0]
        for o in (blind, aware)
    }
    assert error[True] < 0.003 and error[False] > 0.005  # the blind refinement is pulled onto the wall


def test_registration_turns_a_box_round_to_the_face_with_the_bar():
    """A box with a bar on one face fits almost as well half-turned; the flip check finds the face."""
    box = trimesh.creation.box((0.16, 0.12, 0.10))
    bar = trimesh.creation.box((0.10, 0.015, 0.015))
    bar.apply_translation([0.025, -0.0675, 0.0])  # off the face's middle: no exact symmetry is left
    obj = TrackedObject("box", trimesh.util.concatenate([box, bar]))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    X_CO = make_pose(cv2.Rodrigues(np.array([1.9, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0, 0, 0.3]))[0])
    X_CO[:3, 3] = [0.0, 0.0, 0.6]
    depth = obj.render_in_image(K, X_CO, (160, 120))
    obs = Observation(depth, K, mask=depth > 0)
    # The half turn that moves the bar to the back (the others leave the shape as it was).
    turned = max((X_CO @ f for f in obj.flips_O), key=lambda X: add_s(X[None], X_CO[None], obj.samples_O)[0])
    assert add_s(turned[None], X_CO[None], obj.samples_O)[0] > 0.003
    v, u = np.nonzero(obs.mask)
    box_px = square_box((u.min(), v.min(), u.max(), v.max()), 1.3)
    found = _best_flip(obs, _masked(obs), obj, turned, box_px, RegisterConfig())
    assert add(found[None], X_CO[None], obj.samples_O)[0] < 0.005


def test_pixels_another_object_explains_are_no_evidence():
    """A disk posed flat against a tracked wall fits the depth there, but those pixels are the wall's."""
    plate = TrackedObject("plate", trimesh.creation.cylinder(radius=0.1, height=0.01))
    wall = TrackedObject("wall", trimesh.creation.box((0.5, 0.5, 0.02)))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    X_C_wall = make_pose(t=[0.0, 0.0, 0.8])
    X_C_plate = make_pose(t=[0.0, 0.0, 0.795])  # its front face flush with the wall's (0.79 m)
    observed = wall.render_in_image(K, X_C_wall, (160, 120))
    fit_blind, visible_blind, _ = confidence(Observation(observed, K), plate, X_C_plate)
    aware = Observation(observed, K, occluder=observed)
    _, visible_tracking, _ = confidence(aware, plate, X_C_plate)
    _, visible_strict, _ = confidence(aware, plate, X_C_plate, strict=True)
    assert fit_blind > 0.9 and visible_blind > 0.9 and visible_tracking > 0.9
    assert visible_strict < 0.05  # taking a lost plate back there needs evidence of its own


def test_a_hidden_object_follows_the_hand_that_holds_it():
    """A box pushed behind a wall by a hand that stays in view follows the hand while hidden, and stays
    where the hand lets go of it when the hand leaves."""
    obj = TrackedObject("box", trimesh.creation.box((0.08, 0.08, 0.08)))
    wall = TrackedObject("wall", trimesh.creation.box((0.4, 0.4, 0.01)))
    hand = TrackedObject("hand", trimesh.creation.box((0.03, 0.05, 0.03)))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    X_C_wall = make_pose(t=[0.22, 0.0, 0.62])  # hides x > 0.02 at depth 0.62 and beyond
    wall_depth = wall.render_in_image(K, X_C_wall, size)
    backdrop = np.full(size[::-1], 0.9, np.float32)
    # The box slides right (+x) behind the wall, rests, and the hand alone goes back left.
    push = np.r_[np.linspace(-0.12, 0.08, 25), np.full(4, 0.08)]
    box_x = np.r_[push, np.full(8, 0.08)]
    hand_x = np.r_[push, 0.08 - 0.012 * np.arange(1, 9)] - 0.05  # on the box's left face
    tracker = ObjectTracker(obj, make_pose(t=[box_x[0], 0.0, 0.7]))
    steps = []
    for bx, hx in zip(box_x, hand_x, strict=True):
        layers = [
            obj.render_in_image(K, make_pose(t=[bx, 0.0, 0.7]), size),
            hand.render_in_image(K, make_pose(t=[hx, 0.0, 0.58]), size),
            wall_depth,
            backdrop,
        ]
        stack = np.where(np.stack(layers) > 0, np.stack(layers), np.inf).min(axis=0)
        depth = np.where(np.isfinite(stack), stack, 0.0).astype(np.float32)
        steps.append(tracker.step(Observation(depth, K, occluder=wall_depth), np.eye(4)))
    error = np.array([abs(s.X_WO[0, 3] - bx) for s, bx in zip(steps, box_x, strict=True)])
    carried = np.array([s.carried for s in steps])
    hidden = box_x >= 0.07  # wholly behind the wall
    assert carried[hidden[: len(push)].nonzero()[0]].all()
    assert error[: len(push)].max() < 0.015  # followed while pushed in
    assert error[len(push) :].max() < 0.015  # and left where it was let go


def test_a_hidden_object_lowered_before_the_hand_leaves_stays_lowered():
    """A box pushed behind a wall, then lowered 1.5 cm and drawn back a little before the hand lets go and
    goes back: the box is left lowered, where the hand let go, not where it was farthest."""
    obj = TrackedObject("box", trimesh.creation.box((0.08, 0.08, 0.08)))
    wall = TrackedObject("wall", trimesh.creation.box((0.4, 0.4, 0.01)))
    hand = TrackedObject("hand", trimesh.creation.box((0.03, 0.05, 0.03)))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    X_C_wall = make_pose(t=[0.22, 0.0, 0.62])
    wall_depth = wall.render_in_image(K, X_C_wall, size)
    backdrop = np.full(size[::-1], 0.9, np.float32)
    push = np.linspace(-0.12, 0.08, 25)
    # Lowered (+y is down in the image) and drawn back 4 mm: its farthest from the start is before that.
    box_x = np.r_[push, np.linspace(0.08, 0.076, 8), np.full(10, 0.076)]
    box_y = np.r_[np.zeros(25), np.linspace(0.0, 0.015, 8), np.full(10, 0.015)]
    leave = 0.076 - 0.012 * np.arange(1, 9)
    hand_x, hand_y = np.r_[box_x, leave] - 0.05, np.r_[box_y, np.full(8, 0.015)]
    box_x, box_y = np.r_[box_x, np.full(8, 0.076)], np.r_[box_y, np.full(8, 0.015)]
    tracker = ObjectTracker(obj, make_pose(t=[box_x[0], 0.0, 0.7]))
    steps = []
    for bx, by, hx, hy in zip(box_x, box_y, hand_x, hand_y, strict=True):
        layers = [
            obj.render_in_image(K, make_pose(t=[bx, by, 0.7]), size),
            hand.render_in_image(K, make_pose(t=[hx, hy, 0.58]), size),
            wall_depth,
            backdrop,
        ]
        stack = np.where(np.stack(layers) > 0, np.stack(layers), np.inf).min(axis=0)
        depth = np.where(np.isfinite(stack), stack, 0.0).astype(np.float32)
        steps.append(tracker.step(Observation(depth, K, occluder=wall_depth), np.eye(4)))
    # The tracker takes back the frames of the hand leaving (TrackStep.retract), as the track stage does.
    X = [s.X_WO for s in steps]
    for i, s in enumerate(steps):
        if s.retract:
            count, X_WO = s.retract
            X[i - count : i] = [X_WO] * count
    position = np.array([x[:3, 3] for x in X])
    truth = np.stack([box_x, box_y], axis=1)
    assert np.abs(position[-8:, 0] - truth[-8:, 0]).max() < 0.015  # the push lags, as while carried in
    assert np.abs(position[-8:, 1] - truth[-8:, 1]).max() < 0.005, position[-8:]  # and the lowering is kept


def test_the_hand_lets_go_where_it_rested_last():
    """Reach 10 cm in, lower 8 mm across, rest with 2 mm of jitter, then head back and up: the let-go
    is in the rest, after the lowering."""
    rng = np.random.default_rng(0)
    reach = np.c_[-np.linspace(0, 0.1, 20), np.zeros(20), np.zeros(20)]
    lower = np.c_[np.full(10, -0.1), -np.linspace(0, 0.008, 10), np.zeros(10)]
    rest = np.c_[np.full(8, -0.1), np.full(8, -0.008), np.zeros(8)] + rng.normal(0, 0.002, (8, 3))
    leave = np.c_[
        -0.1 + np.array([0.001, 0.004, 0.009, 0.015]),
        -0.008 + np.array([0.0, 0.002, 0.004, 0.007]),
        np.zeros(4),
    ]
    grips = np.r_[reach, lower, rest, leave]
    reached = np.linalg.norm(grips - grips[0], axis=1)
    since = np.arange(len(grips)) >= int(np.argmax(reached[: -len(leave)]))
    index = let_go_index(grips, since, 0.01)
    # The leave's first few millimetres are as small as the jitter: they may count as held.
    assert 30 <= index <= 39 and np.linalg.norm(grips[index] - rest.mean(axis=0)) < 0.005, index


def test_a_hand_beside_a_pot_does_not_turn_it_about_its_axis():
    """A hand touching a pot's side widens its silhouette there; the pull on that edge would turn the pot
    about its axis, which its depth cannot see, by degrees a frame (a plant spun round while carried)."""
    pot = trimesh.creation.cylinder(radius=0.05, height=0.12, sections=48)
    leaf = trimesh.creation.box((0.004, 0.03, 0.03))
    leaf.apply_translation([0.0, 0.0, 0.075])
    obj = TrackedObject("pot", trimesh.util.concatenate([pot, leaf]))
    hand = TrackedObject("hand", trimesh.creation.box((0.03, 0.05, 0.06)))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    X_CO = make_pose(cv2.Rodrigues(np.array([np.pi / 2, 0, 0]))[0], [0.0, 0.0, 0.6])  # standing, seen side-on
    layers = np.stack(
        [
            obj.render_in_image(K, X_CO, size),
            hand.render_in_image(K, make_pose(t=[0.065, 0.0, 0.6]), size),  # against the right side
            np.full(size[::-1], 0.9, np.float32),
        ]
    )
    nearest = np.where(layers > 0, layers, np.inf).min(axis=0)
    obs = Observation(np.where(np.isfinite(nearest), nearest, 0.0).astype(np.float32), K)
    X = refine(obs, obj, X_CO, TrackConfig().refine).X_CO  # one frame's refinement, as the tracker runs it
    turn = np.degrees(np.arccos(np.clip((np.trace(X_CO[:3, :3].T @ X[:3, :3]) - 1) / 2, -1, 1)))
    assert turn < 0.5  # 1.5° without the damping of turns about the axis
    assert np.linalg.norm(X[:3, 3] - X_CO[:3, 3]) < 0.005


def test_a_hand_at_the_objects_depth_does_not_stretch_its_outline():
    """The outline's walk outwards stops at a colour the object does not have: a hand holding a box
    beside its face, at its depth, would otherwise count as more box and pull the pose 8 mm sideways."""
    box = trimesh.creation.box((0.08, 0.08, 0.08))
    box.visual.vertex_colors = [60, 160, 60, 255]
    obj = TrackedObject("box", box)
    hand = TrackedObject("hand", trimesh.creation.box((0.02, 0.06, 0.08)))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    X_CO = make_pose(t=[0.0, 0.0, 0.6])
    layers = np.stack(
        [
            obj.render_in_image(K, X_CO, size),
            hand.render_in_image(K, make_pose(t=[0.05, 0.0, 0.6]), size),  # against the right face
            np.full(size[::-1], 0.9, np.float32),
        ]
    )
    obs = _layered(layers, [[60, 160, 60], [230, 180, 150], [120, 120, 120]], K)
    X = X_CO
    for _ in range(5):
        X = refine(obs, obj, X, TrackConfig().refine).X_CO
    assert np.linalg.norm(X[:3, 3] - X_CO[:3, 3]) < 0.002


def test_a_flat_object_is_not_kept_where_the_image_has_other_colours():
    """A coaster's depth is the table's: a pose slid along the table fits the depth as well as the true
    one. Where the colours disagree the tracker must let go of it rather than report it tracked."""
    disc = trimesh.creation.cylinder(radius=0.05, height=0.004, sections=48)
    disc.apply_translation([0.0, 0.0, 0.002])
    disc.visual.vertex_colors = [170, 60, 40, 255]
    obj = TrackedObject("coaster", disc)
    table = trimesh.creation.box((1.0, 1.0, 0.02))
    table.apply_translation([0.0, 0.0, -0.01])
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    # The camera 50 cm above the table, looking down at 45°; object frame z up.
    X_CW = make_pose(cv2.Rodrigues(np.array([-3 * np.pi / 4, 0, 0]))[0], [0.0, 0.0, 0.5])
    X_WC = np.linalg.inv(X_CW)
    depth_table = TrackedObject("table", table).render_in_image(K, X_CW, size)
    depth_disc = obj.render_in_image(K, X_CW, size)
    on_disc = (depth_disc > 0) & ((depth_table == 0) | (depth_disc <= depth_table))
    depth = np.where(on_disc, depth_disc, depth_table).astype(np.float32)
    rgb = np.where(on_disc[..., None], [170, 60, 40], [110, 100, 90]).astype(np.uint8)
    obs = Observation(depth, K, rgb)
    tracker = ObjectTracker(obj, np.eye(4), TrackConfig(carry=None, hold_colours=True))
    assert tracker.step(obs, X_WC).status == "tracked"  # where it is: the colours agree
    tracker.history = [make_pose(t=[0.12, 0.0, 0.0])]  # as if slid along the table onto bare wood
    step = tracker.step(obs, X_WC)
    if step.status != "lost":  # found again by the search: then where it truly is
        assert np.linalg.norm(step.X_WO[:3, 3]) < 0.005, step.X_WO[:3, 3]


def test_a_still_object_half_hidden_by_a_hand_stays_where_it_fits_best():
    """A vase whose top is behind the hand above it: its outline's pull, unopposed there, walks the
    refinement down into the table a little each frame, each pose fitting the depth worse. The tracker
    keeps the object where it was unless a refinement fits better."""
    cylinder = trimesh.creation.cylinder(radius=0.045, height=0.17, sections=48)
    cylinder.apply_translation([0.0, 0.0, 0.085])
    cylinder.visual.vertex_colors = [60, 90, 170, 255]
    vase = TrackedObject("vase", cylinder)
    table = trimesh.creation.box((1.0, 1.0, 0.01))
    table.apply_translation([0.0, 0.0, -0.005])
    hand = trimesh.creation.box((0.12, 0.08, 0.05))
    hand.apply_translation([0.0, -0.02, 0.19])
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    R_WC = Rotation.from_euler("x", -130, degrees=True).as_matrix()  # 40° down at the vase's middle
    X_WC = make_pose(R_WC, np.array([0.0, 0.0, 0.085]) - 0.6 * R_WC[:, 2])
    X_CW = np.linalg.inv(X_WC)
    layers = np.stack([TrackedObject(n, m).render_in_image(K, X_CW, size) for n, m in
                       (("vase", cylinder), ("table", table), ("hand", hand))])  # fmt: skip
    obs = _layered(layers, [[60, 90, 170], [140, 70, 50], [230, 180, 150]], K)
    drift = {}
    for keep in (True, False):
        config = dataclasses.replace(for_role(TrackConfig(), vase, "target"), keep_better_fit=keep)
        tracker = ObjectTracker(vase, np.eye(4), config)
        for _ in range(12):
            step = tracker.step(obs, X_WC)
        assert step.status == "tracked"
        drift[keep] = float(np.linalg.norm(step.X_WO[:3, 3]))
    assert drift[True] < 0.008 and drift[False] > 0.02, drift


def _disc_on_a_table(mesh_colours, seen_colour) -> tuple[TrackedObject, np.ndarray, Observation]:
    """A coaster-like disc coloured `mesh_colours` (RGBA, or a function of its vertices), seen from 45° above
    at 0.5 m with `seen_colour` on a grey table: (object, X_CW, observation)."""
    disc = trimesh.creation.cylinder(radius=0.05, height=0.004, sections=48)
    disc.visual.vertex_colors = mesh_colours(disc.vertices) if callable(mesh_colours) else mesh_colours
    obj = TrackedObject("coaster", disc)
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    X_CW = make_pose(cv2.Rodrigues(np.array([-3 * np.pi / 4, 0, 0]))[0], [0.0, 0.0, 0.5])
    depth = obj.render_in_image(K, X_CW, (160, 120))
    rgb = np.where((depth > 0)[..., None], seen_colour, [110, 100, 90]).astype(np.uint8)
    return obj, X_CW, Observation(depth, K, rgb)


def test_a_flat_object_is_not_taken_back_tilted_out_of_its_plane():
    """A coaster's pose tilted 10° where it lies fits its colours as well; on a table it can only slide,
    so the tracker does not take such a pose for it, while the flat one stands."""
    obj, X_CW, obs = _disc_on_a_table([170, 60, 40, 255], [170, 60, 40])
    tracker = ObjectTracker(obj, np.eye(4), TrackConfig(carry=None, hold_colours=True))
    tilted = X_CW @ make_pose(cv2.Rodrigues(np.array([np.radians(10), 0, 0]))[0])
    assert tracker._colours_agree(obs, tilted)  # the colours alone would take it
    assert tracker._colours_hold(obs, X_CW, X_CW) and not tracker._colours_hold(obs, tilted, X_CW)


def test_standing_rotations_keep_the_object_up_at_every_turn():
    X_WC = make_pose(Rotation.from_euler("xyz", [-2.3, 0.1, 0.7]).as_matrix(), [0.2, -0.4, 0.5])
    up_O = np.array([0.1, 0.0, 1.0]) / np.linalg.norm([0.1, 0.0, 1.0])
    R_CO = standing_rotations(X_WC[:3, :3].T, up_O, np.array([0.0, 0.0, 1.0]), 36)
    R_WO = X_WC[:3, :3] @ R_CO  # (36, 3, 3)
    np.testing.assert_allclose(R_WO @ up_O, np.tile([0.0, 0.0, 1.0], (36, 1)), atol=1e-9)
    turns = Rotation.from_matrix(R_WO[1:] @ R_WO[0].T).magnitude()
    np.testing.assert_allclose(np.sort(np.minimum(turns, 2 * np.pi - turns))[[0, -1]], [np.pi / 18, np.pi])


def _handled_cup() -> TrackedObject:
    """A cup with a handle on +x: blue body, white handle (vertex colours, as a scan has them)."""
    body = trimesh.creation.cylinder(radius=0.04, height=0.095, sections=48)
    handle = trimesh.creation.box((0.03, 0.012, 0.05))
    handle.apply_translation([0.052, 0.0, 0.0])
    for part, colour in ((body, [40, 70, 200, 255]), (handle, [230, 230, 230, 255])):
        part.visual.vertex_colors = np.tile(colour, (len(part.vertices), 1))
    return TrackedObject("cup", trimesh.util.concatenate([body, handle]))


def test_a_colour_cast_does_not_keep_a_visible_handle_hidden():
    """The phone's white balance and a scan's baked light tint the whole view against the mesh's colours;
    the turn check still finds the handle that the pose has turned out of sight."""
    obj = _handled_cup()
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    size = (160, 120)
    # Standing, seen from the side and a little above, the handle to the right.
    X_CO = make_pose(cv2.Rodrigues(np.array([1.9, 0.0, 0.0]))[0], [0.0, 0.0, 0.5])
    rendered = obj.renderer.render(K, X_CO[None], size, colours=True)
    table = np.full(size[::-1], 0.8, np.float32)
    depth = np.where(rendered.depth[0] > 0, rendered.depth[0], table).astype(np.float32)
    cast = np.array([1.3, 1.0, 0.7])  # a warm white balance
    colour = np.where(rendered.mask[0][..., None], rendered.colour[0], [0.45, 0.3, 0.2]) * cast
    obs = Observation(depth, K, np.clip(colour * 255, 0, 255).astype(np.uint8))
    hidden = spun(X_CO, obj.spin_axis, np.radians([180.0]))[0]  # the handle turned to the back
    check = best_spin(obs, obj, hidden, obj.spin_axis)
    turned = check.X_CO
    assert turned is not None and check.turn == 12
    assert turn_gain(obs, obj, hidden, turned) > 0
    assert add(turned[None], X_CO[None], obj.samples_O)[0] < 0.005


def test_thresholds_are_shares_of_what_the_object_reaches_in_plain_view():
    reference = Reference()
    assert reference.share(0.7) == 0.7 and reference.share(0.5, "colour") == 0.5  # nothing seen yet
    reference.note(0.9, 0.5, lambda: 0.2)  # mostly hidden: no reference
    assert not reference.seen
    reference.note(0.8, 0.95, lambda: 0.2)
    reference.note(0.6, 1.0, lambda: 0.9)  # a worse fit (a drifting pose) never lowers the bar
    assert reference.share(0.5) == pytest.approx(0.4) and reference.share(0.5, "colour") == pytest.approx(0.1)


def test_an_object_whose_depth_fits_less_on_a_phone_is_taken_back():
    """LiDAR noise caps a mug's depth fit below the absolute `recover` even at its true pose: after the
    phone looked away, the tracker takes it back where it is seen again."""
    cylinder = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=48)
    cylinder.apply_translation([0.0, 0.0, 0.05])
    mug = TrackedObject("mug", cylinder)
    table = trimesh.creation.box((1.0, 1.0, 0.01))
    table.apply_translation([0.0, 0.0, -0.005])
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    R_WC = Rotation.from_euler("x", -130, degrees=True).as_matrix()
    X_WC = make_pose(R_WC, np.array([0.0, 0.0, 0.05]) - 0.5 * R_WC[:, 2])
    away = make_pose(Rotation.from_euler("y", 80, degrees=True).as_matrix() @ R_WC, X_WC[:3, 3])
    rng = np.random.default_rng(0)
    statuses = []
    for i in range(16):
        camera = away if 5 <= i < 10 else X_WC
        layers = np.stack([TrackedObject(n, m).render_in_image(K, np.linalg.inv(camera), (160, 120))
                           for n, m in (("mug", cylinder), ("table", table))])  # fmt: skip
        depth = np.where(layers > 0, layers, np.inf).min(axis=0)
        depth = np.where(np.isfinite(depth), depth + rng.normal(0, 0.008, depth.shape), 0).astype(np.float32)
        if i == 0:
            tracker = ObjectTracker(mug, np.eye(4), TrackConfig(carry=None))
            assert confidence(Observation(depth, K), mug, np.linalg.inv(X_WC))[0] < tracker.config.recover
        step = tracker.step(Observation(depth, K), camera)
        statuses.append(step.status)
    assert statuses[5:10] == ["lost"] * 5 and statuses[-1] == "tracked", statuses
    assert np.linalg.norm(step.X_WO[:3, 3]) < 0.005


def test_a_flat_object_whose_colours_a_scan_got_wrong_is_tracked_from_the_first_frame():
    """A scanned mesh's colours (baked light, highlights) can agree with the image far below min_colour
    even at the right pose; what the object shows in its first frame sets the bar."""

    def half_in_another_light(vertices: np.ndarray) -> np.ndarray:
        # Half of it baked in another light than the image shows, beyond what a white balance explains.
        return np.where(vertices[:, :1] > 0, [170, 60, 40, 255], [60, 120, 170, 255])

    obj, X_CW, obs = _disc_on_a_table(half_in_another_light, [150, 110, 50])
    tracker = ObjectTracker(obj, np.eye(4), TrackConfig(carry=None, hold_colours=True))
    assert tracker._colour(obs, X_CW) < TrackConfig().min_colour
    steps = [tracker.step(obs, invert(X_CW)) for _ in range(3)]
    assert [s.status for s in steps] == ["tracked"] * 3
    assert np.linalg.norm(steps[-1].X_WO[:3, 3]) < 0.002


def test_a_white_balance_cast_keeps_colours_agreeing_but_another_colour_does_not():
    """The phone's white balance drifts from the scan's: a cast over the whole object leaves its colours
    agreeing, while an object of another colour at the same place still disagrees."""
    box = trimesh.creation.box(extents=(0.08, 0.06, 0.1))
    box.visual.vertex_colors = np.where(box.vertices[:, :1] > 0, [170, 60, 40, 255], [200, 190, 60, 255])
    obj = TrackedObject("box", box)
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    X_CO = make_pose(Rotation.from_euler("xy", [-40, 30], degrees=True).as_matrix(), [0.0, 0.0, 0.5])
    rendered = obj.renderer.render(K, X_CO[None], (160, 120), colours=True)
    depth, seen = rendered.depth[0], rendered.depth[0] > 0
    cast = np.clip(rendered.colour[0] * 255 * [0.8, 1.0, 1.25], 0, 255)
    other = np.where(seen[..., None], [60, 150, 200], 0)
    box_px = (0.0, 0.0, 160.0, 120.0)
    for rgb, low, high in ((cast, 0.9, 1.0), (other, 0.0, 0.2)):
        obs = Observation(depth, K, rgb.astype(np.uint8))
        colour = score_poses(obs, obj, X_CO[None], box_px, 64).colour[0]
        assert low <= colour <= high


def test_a_turn_found_later_is_taken_back_to_the_frames_before():
    """A one-colour cup tracked turned round, its handle hidden in front of its body: once the camera
    has gone round far enough to show the handle against the table, the frames before are turned too."""
    body = trimesh.creation.cylinder(radius=0.04, height=0.095, sections=48)
    handle = trimesh.creation.box((0.03, 0.012, 0.05))
    handle.apply_translation([0.052, 0.0, 0.0])
    cup = trimesh.util.concatenate([body, handle])
    cup.visual.vertex_colors = np.tile([40, 70, 200, 255], (len(cup.vertices), 1))
    obj = TrackedObject("cup", cup)
    table = trimesh.creation.box((1.0, 1.0, 0.01))
    table.apply_translation([0.0, 0.0, -0.0525])  # the cup's base on the table top
    layers = (obj, TrackedObject("table", table))
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    wrong = spun(np.eye(4), obj.spin_axis, np.radians([180.0]))[0]  # the handle towards the camera
    tracker = ObjectTracker(obj, wrong, TrackConfig(carry=None))
    steps = []
    for azimuth in np.radians(np.linspace(180.0, 100.0, 40)):  # from behind the handle to its side
        X_CW = invert(
            look_at(0.5 * np.array([np.cos(azimuth), np.sin(azimuth), 0.5]), np.zeros(3), [0, 0, 1.0])
        )
        rendered = [m.renderer.render(K, X_CW[None], (160, 120), colours=True) for m in layers]
        depth = np.stack([np.where(r.depth[0] > 0, r.depth[0], np.inf) for r in rendered])
        colour = np.where(depth.argmin(axis=0)[..., None] == 0, rendered[0].colour[0], [0.5, 0.35, 0.2])
        z = np.where(np.isfinite(depth.min(axis=0)), depth.min(axis=0), 0.0).astype(np.float32)
        steps.append(
            tracker.step(Observation(z, K, np.clip(colour * 255, 0, 255).astype(np.uint8)), invert(X_CW))
        )
    turned = [i for i, s in enumerate(steps) if s.turn_back]
    assert len(turned) == 1, turned
    count, X_OT = steps[turned[0]].turn_back
    assert count == turned[0]  # every frame before: nothing had shown the turn
    poses = [s.X_WO @ X_OT if i < turned[0] else s.X_WO for i, s in enumerate(steps)]
    errors = np.degrees([Rotation.from_matrix(X[:3, :3]).magnitude() for X in poses])
    assert np.all(errors < 8.0), errors.round(1)


def test_the_track_stage_turns_back_the_rows_and_masks_of_one_role():
    from types import SimpleNamespace

    from stages.track import _pose_of, _row, _turn_back

    obj = _handled_cup()
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    X_CO = make_pose(cv2.Rodrigues(np.array([1.9, 0.0, 0.0]))[0], [0.0, 0.0, 0.5])
    X_WC = make_pose(t=[0.1, 0.0, 0.0])
    rows, masks = [], []
    for i in range(3):
        frame = SimpleNamespace(index=i, timestamp=i / 30)
        for role in ("source", "target"):
            step = SimpleNamespace(
                X_CO=X_CO, X_WO=X_WC @ X_CO, confidence=0.9, status="tracked", carried=False
            )
            rows.append(_row(frame, role, obj.name, step))
        masks.append(np.packbits(obj.render_in_image(K, X_CO, (160, 120)) > 0, axis=-1))
    X_OT = spun(np.eye(4), obj.spin_axis, np.radians([90.0]))[0]
    _turn_back(rows, masks, "source", obj, K, (160, 120), 2, X_OT)
    source = [r for r in rows if r["role"] == "source"]
    np.testing.assert_allclose(_pose_of(source[0], ""), X_CO, atol=1e-9)  # before the two turned back
    for row in source[1:]:
        np.testing.assert_allclose(_pose_of(row, ""), X_CO @ X_OT, atol=1e-9)
        np.testing.assert_allclose(_pose_of(row, "w"), X_WC @ X_CO @ X_OT, atol=1e-9)
    for row in (r for r in rows if r["role"] == "target"):
        np.testing.assert_allclose(_pose_of(row, ""), X_CO, atol=1e-9)
    turned = np.packbits(obj.render_in_image(K, X_CO @ X_OT, (160, 120)) > 0, axis=-1)
    assert np.array_equal(masks[1], turned) and np.array_equal(masks[2], turned)
    assert not np.array_equal(masks[0], turned)
