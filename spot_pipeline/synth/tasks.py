"""The tasks: object layouts, key poses of the source in the target frame, grasps, constraints; the four
procedural tasks and a pick and place between any two YCB objects."""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh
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
from spot_pipeline.synth.ycb import load_ycb, resolve_ycb, short_name, side_grasp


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


# --- pick and place, any two YCB objects ---------------------------------------------------

YCB_TASK_PREFIX = "ycb:"
_CONTAINERS = ("bowl", "mug", "cups", "pitcher")  # a source goes in these, on everything else
_RAY_POINTS = 2500  # vertices of each mesh used while searching where the source goes


def _first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, direction) -> np.ndarray:
    """(N,) height of the first surface each vertical ray from `origins` meets; NaN where it meets none."""
    directions = np.tile(np.asarray(direction, float), (len(origins), 1))
    hits, rays, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    out = np.full(len(origins), np.nan)
    out[rays] = hits[:, 2]
    return out


def _vertices(mesh: trimesh.Trimesh, count: int | None) -> np.ndarray:
    return mesh.vertices if count is None else mesh.vertices[:: max(1, len(mesh.vertices) // count)]


def place_height(src: ObjectModel, tgt: ObjectModel, xy, yaw: float, count: int | None = None) -> float:
    """Height of the source's base, lowered upright at `xy` turned by `yaw` (target frame), when it first
    touches the target: the table (0) if nothing of the target is under it. `count`: vertices to use of
    each mesh (None: all)."""
    R = _yaw(yaw)
    top = float(tgt.mesh.bounds[1, 2] + src.mesh.bounds[1, 2] + 1.0)
    # Coming down, each source vertex meets the target's uppermost surface under it ...
    p = _vertices(src.mesh, count) @ R.T + [xy[0], xy[1], 0.0]
    under = _first_hits(tgt.mesh, np.c_[p[:, :2], np.full(len(p), top)], [0, 0, -1]) - p[:, 2]
    # ... and each target vertex meets the source's lowest surface over it (a thin rim between vertices).
    q = (_vertices(tgt.mesh, count) - [xy[0], xy[1], 0.0]) @ R
    over = q[:, 2] - _first_hits(src.mesh, np.c_[q[:, :2], np.full(len(q), -top)], [0, 0, 1])
    lifts = np.r_[under, over]
    return float(max(0.0, lifts[~np.isnan(lifts)].max(initial=0.0)))


def place_xy(src: ObjectModel, tgt: ObjectModel, yaw: float) -> np.ndarray:
    """Where over the target the source goes: near the footprint's centre, the lowest place where the
    target holds it up (into a cup rather than on its rim; on a drill rather than in its grip's hole), a
    centimetre off-centre costing as much as a millimetre of height."""
    half = min(tgt.dims.get("half_x", tgt.dims["radius"]), tgt.dims.get("half_y", tgt.dims["radius"]))
    for reach, steps in ((0.3, 3), (0.8, 5)):  # the wider search only where nothing near the centre holds it
        grid = np.linspace(-reach * half, reach * half, steps)
        candidates = np.array([[x, y] for x in grid for y in grid])
        heights = np.array([place_height(src, tgt, c, yaw, _RAY_POINTS) for c in candidates])
        cost = np.where(heights > 0.001, heights + 0.1 * np.linalg.norm(candidates, axis=1), np.inf)
        if np.isfinite(cost).any():
            return candidates[int(np.argmin(cost))]
    return np.zeros(2)


def _fingers(src: ObjectModel) -> np.ndarray:
    """The hand's finger direction in the source frame: into the −y side, or over the top along +x."""
    return np.array([0.0, 1.0, 0.0]) if side_grasp(src) else np.array([1.0, 0.0, 0.0])


def _place_layout(rng, src, tgt) -> Layout:
    # Far enough apart that the two never overlap; fingers towards the target, so that the hand and
    # forearm stay on the far side of the source while it is put down.
    near = max(0.2, src.dims["radius"] + tgt.dims["radius"] + 0.04)
    f = _fingers(src)
    towards = float(np.arctan2(f[1], f[0]))
    return _side_layout(
        rng, (near, near + 0.1), lambda angle: angle + np.pi - towards + rng.uniform(-0.3, 0.3)
    )


def _place_motion(rng, src, tgt, X_TS0, speed) -> Motion:
    p0, yaw0 = X_TS0[:3, 3], _yaw_of(X_TS0)
    yaw_f = yaw0 + rng.uniform(-0.5, 0.5)
    xy = place_xy(src, tgt, yaw_f) + rng.uniform(-0.004, 0.004, 2)
    z = place_height(src, tgt, xy, yaw_f)
    # The carry passes over the target's highest point; the lift rises at least to that height.
    carry = max(z, float(tgt.mesh.bounds[1, 2])) + rng.uniform(0.03, 0.06)
    lift = max(rng.uniform(0.08, 0.15), carry)
    travel = np.linalg.norm(p0[:2] - xy)
    keys = [
        KeyPose(X_TS0, 0.0, "grasp"),
        KeyPose(_pose([*p0[:2], p0[2] + lift], yaw0), max(lift / 0.12, 1.0) * 0.8 * speed, "lift"),
        KeyPose(_pose([*xy, carry], yaw_f), max(travel / 0.22, 1.0) * speed, "carry"),
        KeyPose(_pose([*xy, z + 0.012], yaw_f), max((carry - z) / 0.08, 1.0) * 0.8 * speed, "lower"),
        KeyPose(_pose([*xy, z], yaw_f), 0.5 * speed, "place"),
    ]
    return Motion(keys)


def _place_grasp(src) -> Grasp:
    return Grasp(_hand_pose(src.points["grasp"], _fingers(src)))


def _place_constraints(src, tgt) -> dict:
    xy = place_xy(src, tgt, 0.0)
    return {
        "placement_tolerance_m": 0.02,
        "upright_max_deg": 10.0,
        "target_top_z": place_height(src, tgt, xy, 0.0),  # where the source's base rests (unturned)
        "place_xy": xy.tolist(),
        "target_half_extents_m": [tgt.dims["half_x"], tgt.dims["half_y"]],
        "target_height_m": float(tgt.mesh.bounds[1, 2]),
    }


def _phrase(name: str) -> str:
    """Words for a YCB object in a task description: '065-a_cups' → 'cup'."""
    words = [w for w in short_name(name).split("_") if len(w) > 1]
    return " ".join("cup" if w == "cups" else w for w in words)


def pick_and_place(source: str, target: str) -> TaskSpec:
    """Pick the YCB object `source` up and put it on (or into) the YCB object `target`."""
    source, target = resolve_ycb(source), resolve_ycb(target)
    if source == target:
        raise ValueError(f"source and target are both {source}: pick two different YCB objects")
    on = "in" if any(w in _CONTAINERS for w in short_name(target).split("_")) else "on"
    return TaskSpec(
        f"place-{short_name(source)}-on-{short_name(target)}",
        f"put the {_phrase(source)} {on} the {_phrase(target)}",
        source,
        target,
        _place_layout,
        _place_motion,
        _place_grasp,
        _place_constraints,
    )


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


def task_spec(name: str) -> TaskSpec:
    """A task by name: one of TASKS, or a YCB pick and place given as `ycb:SOURCE,TARGET` (YCB names,
    short names or numbers: `ycb:005_tomato_soup_can,024_bowl`) or by its name `place-SOURCE-on-TARGET`."""
    if name in TASKS:
        return TASKS[name]
    named = re.fullmatch(r"place-([^-]+)-on-([^-]+)", name)
    if name.startswith(YCB_TASK_PREFIX):
        pair = [p.strip() for p in name[len(YCB_TASK_PREFIX) :].split(",")]
    elif named:
        pair = [named.group(1), named.group(2)]
    else:
        raise ValueError(
            f"unknown task {name!r} (tasks: {', '.join(TASKS)}, or {YCB_TASK_PREFIX}SOURCE,TARGET with two "
            "YCB objects, e.g. ycb:005_tomato_soup_can,024_bowl)"
        )
    if len(pair) != 2 or not all(pair):
        raise ValueError(
            f"expected {YCB_TASK_PREFIX}SOURCE,TARGET (e.g. ycb:tomato_soup_can,bowl), not {name!r}"
        )
    return pick_and_place(*pair)


def _object(name: str) -> ObjectModel:
    return OBJECTS[name]() if name in OBJECTS else load_ycb(name)


def task_objects(task: TaskSpec) -> tuple[ObjectModel, ObjectModel]:
    """The source and target models of a task (procedural objects or YCB objects)."""
    return _object(task.source), _object(task.target)
