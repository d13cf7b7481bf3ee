"""The four tasks: object layouts, key poses of the source in the target frame, grasps, constraints."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import compose, interpolate, invert, make_pose
from spot_pipeline.synth.meshes import OBJECTS, ObjectModel
from spot_pipeline.synth.trajectory import (
    KeyPose,
    key_pose_times,
    min_jerk,
    sample_key_poses,
    tremor,
)


def _yaw(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0, 0, angle]).as_matrix()


def _pose(position, yaw: float) -> np.ndarray:
    return make_pose(_yaw(yaw), position)


def _yaw_of(X: np.ndarray) -> float:
    return float(np.arctan2(X[1, 0], X[0, 0]))


@dataclass
class Layout:
    """Where things start on the table (table frame: z up, camera roughly along −y)."""

    X_TabT: np.ndarray
    X_TabS0: np.ndarray


@dataclass
class Motion:
    """Key poses of the source's control frame in the target frame, after the grasp."""

    keys: list[KeyPose]
    X_S_ctrl: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass
class Grasp:
    """Where the hand holds the source: X_SH, the hand's pose in the source frame."""

    X_SH: np.ndarray


@dataclass
class TaskSpec:
    """A task: its objects, how a demo lays them out and moves the source, and its constraints."""

    name: str
    description: str
    source: str
    target: str
    layout: Callable[[np.random.Generator, ObjectModel, ObjectModel], Layout]
    motion: Callable[[np.random.Generator, ObjectModel, ObjectModel, np.ndarray, float], Motion]
    grasp: Callable[[ObjectModel], Grasp]
    constraints: Callable[[ObjectModel, ObjectModel], dict]
    target_turn_free: bool = False  # the task ignores how the target is turned about its axis


def _hand_pose(point, finger_dir) -> np.ndarray:
    """Hand frame (fingers along +x) with fingers pointing along finger_dir at a grasp point."""
    x = np.asarray(finger_dir, float) / np.linalg.norm(finger_dir)
    z = np.array([0.0, 0.0, 1.0])
    z = z - x * (x @ z)
    z /= np.linalg.norm(z)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    return make_pose(R, np.asarray(point, float) - 0.05 * x)


def _side_layout(rng, distance=(0.2, 0.3), source_yaw=None) -> Layout:
    """Target near the table origin, source to its left or right, both facing the camera."""
    X_TabT = _pose([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0], rng.uniform(-np.pi, np.pi))
    side = rng.choice([-1.0, 1.0])
    angle = (0.0 if side > 0 else np.pi) + rng.uniform(-0.6, 0.6)
    d = rng.uniform(*distance)
    position = X_TabT[:3, 3] + d * np.array([np.cos(angle), np.sin(angle), 0])
    yaw = rng.uniform(-np.pi, np.pi) if source_yaw is None else source_yaw(angle)
    return Layout(X_TabT, _pose(position, yaw))


# --- mug on coaster -------------------------------------------------------------------------


def _mug_layout(rng, src, tgt) -> Layout:
    return _side_layout(rng)


def _mug_motion(rng, src, tgt, X_TS0, speed) -> Motion:
    p0, yaw0 = X_TS0[:3, 3], _yaw_of(X_TS0)
    top = tgt.dims["height"]
    xy = rng.uniform(-0.008, 0.008, 2)
    yaw_f = yaw0 + rng.uniform(-0.6, 0.6)
    travel = np.linalg.norm(p0[:2] - xy)
    keys = [
        KeyPose(X_TS0, 0.0, "grasp"),
        KeyPose(_pose(p0 + [0, 0, rng.uniform(0.08, 0.12)], yaw0), 0.8 * speed, "lift"),
        KeyPose(_pose([*xy, top + rng.uniform(0.06, 0.09)], yaw_f), max(travel / 0.22, 1.0) * speed, "carry"),
        KeyPose(_pose([*xy, top + 0.012], yaw_f), 0.8 * speed, "lower"),
        KeyPose(_pose([*xy, top], yaw_f), 0.5 * speed, "place"),
    ]
    return Motion(keys)


def _mug_grasp(src) -> Grasp:
    return Grasp(_hand_pose(src.points["handle"] + [0.012, 0, 0], [-1, 0, 0]))


def _mug_constraints(src, tgt) -> dict:
    return {"placement_tolerance_m": 0.02, "upright_max_deg": 10.0, "target_top_z": tgt.dims["height"]}


# --- plant in vase --------------------------------------------------------------------------


def _plant_motion(rng, src, tgt, X_TS0, speed) -> Motion:
    p0, yaw0 = X_TS0[:3, 3], _yaw_of(X_TS0)
    rim, floor, c = tgt.dims["height"], tgt.dims["floor"], tgt.dims["clearance"]
    xy = rng.uniform(-c / 5, c / 5, 2)
    yaw_f = yaw0 + rng.uniform(-0.5, 0.5)
    travel = np.linalg.norm(p0[:2] - xy)
    keys = [
        KeyPose(X_TS0, 0.0, "grasp"),
        KeyPose(_pose([*p0[:2], rim + rng.uniform(0.04, 0.06)], yaw0), 1.0 * speed, "lift"),
        KeyPose(_pose([*xy, rim + rng.uniform(0.03, 0.05)], yaw_f), max(travel / 0.2, 1.0) * speed, "carry"),
        KeyPose(_pose([*xy, rim + 0.004], yaw_f), 0.9 * speed, "align"),
        KeyPose(_pose([*xy, floor], yaw_f), 1.4 * speed, "insert"),
    ]
    return Motion(keys)


def _plant_grasp(src) -> Grasp:
    return Grasp(_hand_pose([-0.015, 0, src.dims["pot_height"] + 0.05], [1, 0, 0]))


def _plant_constraints(src, tgt) -> dict:
    return {
        "clearance_m": tgt.dims["clearance"],
        "pot_radius_m": src.dims["radius"],
        "pot_height_m": src.dims["pot_height"],
        "rim_z": tgt.dims["height"],
        "floor_z": tgt.dims["floor"],
        "vertical_final_approach": True,
    }


# --- pour water -----------------------------------------------------------------------------


def _pour_layout(rng, src, tgt) -> Layout:
    layout = _side_layout(rng, distance=(0.25, 0.33))
    # Spout (kettle +x) towards the mug, so the pour needs only a short turn.
    towards = layout.X_TabT[:3, 3] - layout.X_TabS0[:3, 3]
    yaw = np.arctan2(towards[1], towards[0]) + rng.uniform(-0.5, 0.5)
    layout.X_TabS0 = _pose(layout.X_TabS0[:3, 3], yaw)
    return layout


def _pour_motion(rng, src, tgt, X_TS0, speed) -> Motion:
    tip = src.points["spout_tip"]
    X_S_ctrl = make_pose(t=tip)  # the spout tip is the point that must stay over the mug
    X_T_ctrl0 = X_TS0 @ X_S_ctrl
    p0 = X_TS0[:3, 3]
    away = p0[:2] / np.linalg.norm(p0[:2])
    yaw = float(np.arctan2(-away[1], -away[0]))
    above_mug = np.array([*(away * tgt.dims["radius"] * 0.3), tgt.dims["height"] + rng.uniform(0.05, 0.07)])
    tilt = np.radians(rng.uniform(60, 90))
    R_pour = _yaw(yaw)
    R_tilted = R_pour @ Rotation.from_rotvec([0, tilt, 0]).as_matrix()  # spout (+x) dips
    # Put back where it stood, give or take a centimetre: the end of the task is its start.
    rest = p0 + np.array([*rng.uniform(-0.01, 0.01, 2), 0])
    keys = [
        KeyPose(X_T_ctrl0, 0.0, "grasp"),
        KeyPose(make_pose(X_T_ctrl0[:3, :3], X_T_ctrl0[:3, 3] + [0, 0, 0.1]), 0.9 * speed, "lift"),
        KeyPose(make_pose(R_pour, above_mug), 1.6 * speed, "carry"),
        KeyPose(make_pose(R_tilted, above_mug), 1.2 * speed, "tilt"),
        KeyPose(make_pose(R_tilted, above_mug), rng.uniform(1.0, 2.0) * speed, "pour"),
        KeyPose(make_pose(R_pour, above_mug), 1.0 * speed, "untilt"),
        KeyPose(
            make_pose(R_pour, (make_pose(R_pour, rest + [0, 0, 0.08]) @ X_S_ctrl)[:3, 3]),
            1.5 * speed,
            "return",
        ),
        KeyPose(make_pose(R_pour, (make_pose(R_pour, rest) @ X_S_ctrl)[:3, 3]), 0.8 * speed, "place"),
    ]
    return Motion(keys, X_S_ctrl)


def _pour_grasp(src) -> Grasp:
    return Grasp(_hand_pose(src.points["handle"] + [0, 0, 0.045], [1, 0, 0]))


def _pour_constraints(src, tgt) -> dict:
    return {
        "upright_max_deg": 10.0,
        "pour_tilt_deg": [60.0, 90.0],
        "spout_tip": src.points["spout_tip"].tolist(),
        "target_radius_m": tgt.dims["radius"],
        "target_top_z": tgt.dims["height"],
    }


# --- plate into oven ------------------------------------------------------------------------


def _oven_layout(rng, src, tgt) -> Layout:
    X_TabT = _pose([0, rng.uniform(0.05, 0.1), 0], -np.pi / 2 + rng.uniform(-0.6, 0.6))
    mouth_dir = X_TabT[:3, :3] @ np.array([1.0, 0, 0])
    lateral = np.array([-mouth_dir[1], mouth_dir[0], 0])
    position = (
        X_TabT[:3, 3]
        + mouth_dir * (tgt.dims["depth"] / 2 + src.dims["radius"] + rng.uniform(0.1, 0.15))
        + lateral * rng.choice([-1, 1]) * rng.uniform(0.12, 0.2)
    )
    # The hand holds the rim on the plate's −x side; face it away from the oven.
    yaw = np.arctan2(mouth_dir[1], mouth_dir[0]) + np.pi + rng.uniform(-0.2, 0.2)
    return Layout(X_TabT, _pose(position, yaw))


def _oven_motion(rng, src, tgt, X_TS0, speed) -> Motion:
    p0 = X_TS0[:3, 3]
    r, half_depth, slot_z = src.dims["radius"], tgt.dims["depth"] / 2, tgt.dims["slot_z"]
    y = rng.uniform(-0.01, 0.01)
    carry_z = slot_z + (tgt.dims["slot_height"] - src.dims["height"]) / 2
    yaw = np.pi + rng.uniform(-0.05, 0.05)  # rim towards the mouth, as laid out
    keys = [
        KeyPose(X_TS0, 0.0, "grasp"),
        KeyPose(_pose([*p0[:2], carry_z + 0.04], _yaw_of(X_TS0)), 0.9 * speed, "lift"),
        KeyPose(_pose([half_depth + r + 0.05, y, carry_z], yaw), 1.5 * speed, "carry"),
        KeyPose(_pose([half_depth + r + 0.004, y, carry_z], yaw), 0.7 * speed, "align"),
        KeyPose(_pose([half_depth - r + 0.012, y, carry_z], yaw), 1.6 * speed, "insert"),
        KeyPose(_pose([half_depth - r + 0.012, y, slot_z], yaw), 0.5 * speed, "place"),
    ]
    return Motion(keys)


def _oven_grasp(src) -> Grasp:
    return Grasp(_hand_pose(src.points["rim"] + [0.01, 0, 0], [1, 0, 0]))


def _oven_constraints(src, tgt) -> dict:
    return {
        "flat_max_deg": 10.0,
        "slot_z": tgt.dims["slot_z"],
        "slot_height_m": tgt.dims["slot_height"],
        "slot_width_m": tgt.dims["slot_width"],
        "mouth_x": tgt.dims["depth"] / 2,
    }


TASKS: dict[str, TaskSpec] = {
    "mug-on-coaster": TaskSpec(
        "mug-on-coaster",
        "put the mug on the coaster",
        "mug",
        "coaster",
        _mug_layout,
        _mug_motion,
        _mug_grasp,
        _mug_constraints,
    ),
    "plant-in-vase": TaskSpec(
        "plant-in-vase",
        "put the plant in the vase",
        "plant",
        "vase",
        lambda rng, s, t: _side_layout(rng, (0.22, 0.3)),
        _plant_motion,
        _plant_grasp,
        _plant_constraints,
    ),
    "pour-water": TaskSpec(
        "pour-water",
        "pour water from the kettle into the mug",
        "kettle",
        "mug",
        _pour_layout,
        _pour_motion,
        _pour_grasp,
        _pour_constraints,
        target_turn_free=True,  # the mug's handle does not matter to a pour
    ),
    "plate-into-oven": TaskSpec(
        "plate-into-oven",
        "slide the plate into the oven",
        "plate",
        "oven",
        _oven_layout,
        _oven_motion,
        _oven_grasp,
        _oven_constraints,
    ),
}


@dataclass
class DemoMotion:
    """Everything that moves in one demo, per frame, in the table and target frames."""

    times: np.ndarray  # (N,) seconds from the first frame
    X_TabT: np.ndarray  # (4, 4) target on the table (static)
    X_TS: np.ndarray  # (N, 4, 4) source in target
    X_TH: np.ndarray  # (N, 4, 4) hand in target
    hand_visible: np.ndarray  # (N,) bool
    grasp_frame: int
    release_frame: int
    segments: dict[str, list[int]]  # label → [first frame, last frame]


def plan_demo(
    task: TaskSpec,
    src: ObjectModel,
    tgt: ObjectModel,
    rng: np.random.Generator,
    fps: float,
    duration: float | None = None,
) -> DemoMotion:
    """Sample one demonstration: layout, timing, key poses, tremor and the hand's approach."""
    layout = task.layout(rng, src, tgt)
    X_TS0 = invert(layout.X_TabT) @ layout.X_TabS0
    motion = task.motion(rng, src, tgt, X_TS0, rng.uniform(0.85, 1.2))
    t_grasp, hold, approach, tail = rng.uniform(1.0, 1.4), 0.25, 0.9, rng.uniform(0.9, 1.3)
    motion_time = sum(k.duration for k in motion.keys[1:])
    natural = t_grasp + hold + motion_time + hold + tail
    scale = 1.0 if duration is None else duration / natural
    t_grasp, hold, approach, tail = t_grasp * scale, hold * scale, approach * scale, tail * scale
    for k in motion.keys[1:]:
        k.duration *= scale
    n = round(natural * scale * fps)
    times = np.arange(n) / fps
    t_move = t_grasp + hold
    X_Tctrl = sample_key_poses(motion.keys, t_move, times)
    X_TS = X_Tctrl @ invert(motion.X_S_ctrl)
    arrivals = key_pose_times(motion.keys, t_move)
    t_release = arrivals[-1] + hold

    grasp_frame = int(np.ceil(t_grasp * fps))
    release_frame = min(int(np.ceil(t_release * fps)), n - 1)
    segments = {}
    for k, (start, end) in zip(motion.keys[1:], itertools.pairwise(arrivals), strict=True):
        segments[k.label] = [int(np.ceil(start * fps)), min(int(np.floor(end * fps)), n - 1)]

    # Tremor while held, faded in and out so that rest poses stay exact; steadier when inserting.
    held = np.clip(np.minimum(times - t_grasp, t_release - times) / (0.25 * scale), 0, 1)
    if "insert" in segments:
        a, b = segments["insert"]
        held[a : b + 1] *= 0.3
    shake = tremor(rng, n, fps)
    rotvec = Rotation.from_matrix(shake[:, :3, :3]).as_rotvec() * held[:, None]
    shake[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    shake[:, :3, 3] *= held[:, None]
    X_TS = X_TS @ shake

    # The hand: rigid on the source from grasp to release, approaching before and leaving after.
    X_SH = task.grasp(src).X_SH
    X_TH = X_TS @ X_SH
    back_off = make_pose(t=[-0.28, 0.0, 0.14])
    far_before = compose(X_TH[grasp_frame], back_off)
    far_after = compose(X_TH[release_frame], back_off)
    at_grasp, at_release = X_TH[grasp_frame].copy(), X_TH[release_frame].copy()
    visible = (times >= t_grasp - approach) & (times <= t_release + approach)
    for i in np.nonzero(visible)[0]:
        if times[i] < t_grasp:
            s = min_jerk((times[i] - (t_grasp - approach)) / approach)
            X_TH[i] = interpolate(far_before, at_grasp, float(s))
        elif times[i] > t_release:
            s = min_jerk((times[i] - t_release) / approach)
            X_TH[i] = interpolate(at_release, far_after, float(s))
    return DemoMotion(times, layout.X_TabT, X_TS, X_TH, visible, grasp_frame, release_frame, segments)


def task_objects(task: TaskSpec) -> tuple[ObjectModel, ObjectModel]:
    """The source and target models of a task."""
    return OBJECTS[task.source](), OBJECTS[task.target]()
