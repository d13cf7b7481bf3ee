"""Grasps for the Panda gripper from the source mesh alone: antipodal point pairs within the gripper's
opening, every approach around the closing axis, kept when the hand clears the object, the table and,
along the demonstrations, the target."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert, make_pose, transform_points
from spot_pipeline.sim.bodies import solid

# The gripper in its grasp frame E (z out of the fingers, fingers closing along y), from the
# pybullet_data Panda: finger pads 2.4 cm wide and 6 cm long ending 1.1 cm past E, the hand behind.
FINGER_HALF_X = 0.012
FINGER_Z = (-0.05, 0.011)
FINGER_THICKNESS = 0.02
OPEN_HALF_WIDTH = 0.04
HAND_HALF = (0.032, 0.105)
HAND_Z = (-0.135, -0.05)
HAND_REACH = float(np.hypot(HAND_HALF[1], HAND_Z[0]))  # from E to the hand's farthest corner


@dataclass
class GraspConfig:
    """How many pairs to try and what a pair must satisfy."""

    samples: int = 1500
    min_width_m: float = 0.003
    max_width_m: float = 0.07
    antipodal_deg: float = 15.0
    approaches: int = 12  # approach directions tried around each closing axis
    symmetry_turns: int = 12  # turns of each grasp about a symmetric source's axis
    clearance_m: float = 0.003  # the hand keeps this far from surfaces it does not hold
    table_clearance_m: float = 0.006
    table_grasps: int = 5  # a source with fewer grasps than this clear of the table starts on a riser
    riser_grasps: int = 50  # that lifts it until this many clear
    riser_margin_m: float = 0.01  # and this much more, for the error of the observed pose


OBSTACLE_CHUNK = 512  # grasps whose hand is tested against an obstacle's points at once
SHARED_PATHS = 8  # sets of demo paths whose grasps' clear shares are kept


@dataclass
class Grasp:
    """A gripper pose in the source frame and the opening it closes on."""

    X_SE: np.ndarray  # (4, 4)
    width: float
    score: float = 0.0
    clear: float = 1.0  # the share of the demos' keyframes the hand gets through (`choose`)


def _gripper_hits(points_E: np.ndarray, half_width, clearance: float, open_fingers: bool):
    """Whether any of the points (M, 3), in the grasp frame, lies inside the hand or a finger; for a batch
    of grasps, points (G, M, 3) and half widths (G,) give (G,) bools."""
    x, y, z = points_E[..., 0], np.abs(points_E[..., 1]), points_E[..., 2]
    hand = (np.abs(x) < HAND_HALF[0] + clearance) & (y < HAND_HALF[1] + clearance)
    hand &= (z > HAND_Z[0] - clearance) & (z < HAND_Z[1] + clearance)
    # Open fingers sweep everything between the opening and the held surfaces as they close.
    inner = np.asarray(half_width)[..., None] + clearance
    outer = (OPEN_HALF_WIDTH if open_fingers else inner) + FINGER_THICKNESS + clearance
    finger = (np.abs(x) < FINGER_HALF_X + clearance) & (z > FINGER_Z[0]) & (z < FINGER_Z[1] + clearance)
    finger &= (y > inner) & (y < outer)
    hits = (hand | finger).any(axis=-1)
    return bool(hits) if hits.ndim == 0 else hits


def gripper_corners(half_width: float = OPEN_HALF_WIDTH) -> np.ndarray:
    """(16, 3) corners of the hand and finger boxes in the grasp frame."""
    boxes = [
        ((-HAND_HALF[0], HAND_HALF[0]), (-HAND_HALF[1], HAND_HALF[1]), HAND_Z),
        (
            (-FINGER_HALF_X, FINGER_HALF_X),
            (-half_width - FINGER_THICKNESS, half_width + FINGER_THICKNESS),
            FINGER_Z,
        ),
    ]
    return np.array([[x, y, z] for bx, by, bz in boxes for x in bx for y in by for z in bz])


def mass_centre(mesh: trimesh.Trimesh) -> np.ndarray:
    """(3,) the centre of mass, as the simulator places it."""
    return solid(mesh).center_mass


def _frame(centre: np.ndarray, closing: np.ndarray, approach: np.ndarray) -> np.ndarray:
    y = closing / np.linalg.norm(closing)
    z = approach - y * (approach @ y)
    z /= np.linalg.norm(z)
    return make_pose(np.stack([np.cross(y, z), y, z], axis=1), centre)


def candidates(
    mesh: trimesh.Trimesh, config: GraspConfig | None = None, seed: int = 0, symmetric_z: bool = False
) -> list[Grasp]:
    """Antipodal grasps on the mesh that clear the mesh itself, every approach around each pair; for a
    mesh that looks the same turned about its z axis, each also turned about it (a plate's rim is held
    on the side away from the oven, wherever the samples fell)."""
    config = config or GraspConfig()
    points, faces = trimesh.sample.sample_surface(mesh, config.samples, seed=seed)
    normals = mesh.face_normals[faces]
    origins = points - normals * 1e-4
    hits, rays, hit_faces = mesh.ray.intersects_location(origins, -normals, multiple_hits=False)
    surface, _ = trimesh.sample.sample_surface_even(mesh, 4000, seed=seed)
    tree = cKDTree(surface)
    cos_min = np.cos(np.radians(config.antipodal_deg))
    out = []
    for hit, ray, face in zip(hits, rays, hit_faces, strict=True):
        p, n = points[ray], normals[ray]
        width = float(np.linalg.norm(hit - p))
        if not config.min_width_m <= width <= config.max_width_m or mesh.face_normals[face] @ n > -cos_min:
            continue
        centre = (p + hit) / 2
        near = surface[tree.query_ball_point(centre, HAND_REACH)]
        base = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        for angle in np.linspace(0, 2 * np.pi, config.approaches, endpoint=False):
            approach = np.cos(angle) * base + np.sin(angle) * np.cross(n, base)
            X_SE = _frame(centre, -n, approach)
            near_E = transform_points(invert(X_SE), near)
            pinched = np.abs(near_E[:, 1]) <= width / 2 + config.clearance_m
            if _gripper_hits(near_E[~pinched], width / 2, config.clearance_m, open_fingers=True):
                continue
            out.append(Grasp(X_SE, width))
    if symmetric_z:
        turns = np.linspace(0, 2 * np.pi, config.symmetry_turns, endpoint=False)
        turned = Rotation.from_rotvec(np.outer(turns, [0.0, 0.0, 1.0])).as_matrix()
        out = [Grasp(make_pose(R) @ g.X_SE, g.width) for R in turned for g in out]
    return out


@dataclass
class TargetSurface:
    """Points on the target's surface and their search tree, for the hand's clearance along the demos."""

    points: np.ndarray  # (N, 3)
    tree: cKDTree
    floor: float  # the target's lowest z (the table, for a target standing upright)
    # (paths, grasp) → clear share, kept for the episodes that ask again (every one, but a symmetric
    # source's paths are turned to its start: one set of paths per episode then, so only the newest
    # SHARED_PATHS sets are kept)
    shares: dict = field(default_factory=dict)

    @classmethod
    def of(cls, target: trimesh.Trimesh) -> TargetSurface:
        """Sampled once per target: every episode's grasp choice reads it."""
        points, _ = trimesh.sample.sample_surface_even(target, 20000, seed=1)
        return cls(points, cKDTree(points), float(target.bounds[0, 2]))


def _lowest_z(X_WS: np.ndarray, X_SE: np.ndarray) -> np.ndarray:
    """(G,) the world height of the open gripper's lowest corner at each grasp X_SE (G, 4, 4)."""
    X_WE = X_WS @ X_SE
    return (gripper_corners() @ X_WE[:, :3, :3].transpose(0, 2, 1) + X_WE[:, None, :3, 3])[..., 2].min(axis=1)


def riser_height(
    grasps: list[Grasp], X_WS: np.ndarray, source: trimesh.Trimesh, config: GraspConfig | None = None
) -> float:
    """How far the source, resting on the table at X_WS, must be raised for `riser_grasps` of the grasps
    to clear the table; 0 where `table_grasps` already do. A parallel gripper cannot pinch a plate lying
    flat, whose rim a hand lifts by sliding fingers under it."""
    config = config or GraspConfig()
    if not grasps:
        return 0.0
    bottom = transform_points(X_WS, source.vertices)[:, 2].min()
    lowest = _lowest_z(X_WS, np.stack([g.X_SE for g in grasps])) - bottom
    needed = np.sort(config.table_clearance_m - lowest)
    if np.sum(needed <= 0) >= min(config.table_grasps, len(grasps)):
        return 0.0
    needed = needed[min(config.riser_grasps, len(grasps)) - 1]
    return float(np.ceil((needed + config.riser_margin_m) / 0.01) * 0.01)


def choose(
    grasps: list[Grasp],
    X_WS: np.ndarray,
    table_z: float,
    source: trimesh.Trimesh,
    target: TargetSurface,
    paths_X_TS: list[np.ndarray],
    config: GraspConfig | None = None,
    feasible=None,
    limit: int = 300,
    obstacle_W: np.ndarray | None = None,
) -> Grasp | None:
    """The best grasp for the source resting at X_WS: approached from above where possible, near the
    centre of mass, clear of the table (and of obstacle_W (N, 3), points on what the source stands on),
    and clear of the target along every demonstrated path (paths_X_TS: per demo (K, 4, 4) source-in-target
    keyframes). `feasible(X_WE)` may veto (reach)."""
    config = config or GraspConfig()
    if not grasps:
        return None
    down = np.array([0.0, 0.0, -1.0])
    centre_S = mass_centre(source)
    size = float(np.linalg.norm(source.extents))
    corners = gripper_corners()
    X_SE = np.stack([g.X_SE for g in grasps])  # (G, 4, 4)
    widths = np.array([g.width for g in grasps])
    X_WE = X_WS @ X_SE
    keep = _lowest_z(X_WS, X_SE) >= table_z + config.table_clearance_m
    if obstacle_W is not None:
        X_EW = invert(X_WE)
        for start in range(0, len(grasps), OBSTACLE_CHUNK):  # (chunk, points, 3) at a time
            part = slice(start, start + OBSTACLE_CHUNK)
            ahead = np.flatnonzero(keep[part]) + start
            points_E = obstacle_W @ X_EW[ahead, :3, :3].transpose(0, 2, 1) + X_EW[ahead, None, :3, 3]
            keep[ahead] &= ~_gripper_hits(points_E, widths[ahead] / 2, config.clearance_m, open_fingers=True)
    top_down = X_WE[:, :3, 2] @ down
    lever = np.linalg.norm((X_SE[:, :3, 3] - centre_S)[:, :2], axis=1) / size
    # Thin walls pinch badly: the finger pads meet them along a line and the object pivots.
    grip = np.minimum(widths, 0.02) / 0.02
    score = 2.0 * top_down - lever + 1.5 * grip
    kept = np.flatnonzero(keep)
    scored = [(float(score[i]), grasps[i]) for i in kept[np.argsort(-score[kept], kind="stable")]]
    ranked = []
    paths_key = hashlib.sha1(np.concatenate(paths_X_TS).tobytes()).hexdigest()
    known = target.shares.get(paths_key)
    if known is None:
        if len(target.shares) >= SHARED_PATHS:
            target.shares.pop(next(iter(target.shares)))  # the oldest
        known = target.shares[paths_key] = {}
    for score, g in scored[:limit]:
        key = (g.X_SE.tobytes(), g.width)
        if key not in known:
            known[key] = _clear_share(g, paths_X_TS, corners, target, config)
        clear = known[key]
        ranked.append((clear, score, g))
        if clear == 1.0 and (feasible is None or feasible(X_WS @ g.X_SE)):
            return Grasp(g.X_SE, g.width, score, clear)
    # No grasp clears the target all the way (a plate pushed into a slot): the one that gets furthest.
    ranked.sort(key=lambda r: (-r[0], -r[1]))
    for clear, score, g in ranked:
        if clear > 0.5 and (feasible is None or feasible(X_WS @ g.X_SE)):
            return Grasp(g.X_SE, g.width, score, clear)
    return None


def hand_hits(
    X_TE: np.ndarray,
    width: float,
    target: TargetSurface,
    config: GraspConfig | None = None,
    corners: np.ndarray | None = None,
) -> bool:
    """Whether the hand closed on `width` at X_TE (in the target frame) touches the target or reaches
    below its floor (the table)."""
    config = config or GraspConfig()
    corners = gripper_corners() if corners is None else corners
    if transform_points(X_TE, corners)[:, 2].min() < target.floor + config.table_clearance_m:
        return True
    near = target.points[target.tree.query_ball_point(X_TE[:3, 3], HAND_REACH)]
    return bool(
        len(near)
        and _gripper_hits(
            transform_points(invert(X_TE), near), width / 2, config.clearance_m, open_fingers=False
        )
    )


def _clear_share(g, paths_X_TS, corners, target: TargetSurface, config) -> float:
    """Mean over the demos of the share of their keyframes after the start (where the source stands now,
    which may not be where it stood in the demo) the hand gets through before touching the target or the
    table (1: clear throughout)."""
    shares = []
    for X_TS in paths_X_TS:
        X_TS = X_TS[1:]
        clear = 0
        for X in X_TS:
            if hand_hits(X @ g.X_SE, g.width, target, config, corners):
                break
            clear += 1
        shares.append(clear / max(len(X_TS), 1))
    return float(np.mean(shares)) if shares else 1.0
