"""A hand and forearm holding the source: the palm against it, fingers and thumb closed round it.

Everything is in the tasks' hand frame H: fingers along +x, origin 5 cm behind the grasp point, the
source at inv(X_SH). How the palm is turned about x (its normal) and where exactly it sits are not
given by the tasks, so placements are searched for the one whose digits wrap the object best
without entering it. Each digit closes the way a hand closes on a handle: joint by joint from the
knuckle out, every joint bends in the digit's plane (through its base, spanned by +x and the palm's
normal) until its phalanx touches the object's surface; the thumb bends the other way, opposing.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from spot_pipeline.synth.texture import value_noise

PALM_HALF = np.array([0.045, 0.04, 0.0125])  # half length (along the fingers), half width, half thickness
PALM_CLEARANCE = 0.005  # the palm stops this far short of the object
MAX_BACK_OFF = 0.08  # the palm moves back along −x at most this far to clear the object
TOUCH = 0.0015  # a phalanx whose surface is within this of the object's touches it
TIP_NEAR = 0.01  # a fingertip this close to the object's surface rests on it
FINALISTS = 3  # placements closed again, finely, on the mesh itself
THUMB_TILT_DEG = 30.0  # the thumb closes across the palm as well as towards it
ROLLS_DEG = (0.0, 90.0, 180.0, 270.0)  # palm normal +z, −y, −z, +y in H
# Where the palm sits beyond its roll: moved along −normal away from the object (offset), farther
# back than just clears it so that the fingers have room to bend (extra), and sideways (shift).
START_OFFSETS, START_EXTRAS, START_SHIFTS = (0.0, 0.016, 0.032), (0.0, 0.02), (-0.01, 0.0, 0.01)
STEPS = {"offset": 0.008, "extra": 0.01, "shift": 0.01}
LIMITS = {"offset": (0.0, 0.04), "extra": (0.0, 0.03), "shift": (-0.03, 0.03)}
FOREARM_LENGTH = 0.28
WRIST_SEMI, ELBOW_SEMI = (0.03, 0.02), (0.04, 0.034)  # forearm semi-axes: across the palm, along its normal
SLEEVE_END_SEMI = (0.047, 0.041)
FOREARM_TILTS_DEG = (20.0, 30.0, 40.0, 55.0, 70.0)  # up from −x; the first that clears the object
FOREARM_YAWS_DEG = (0.0, 20.0, -20.0, 40.0, -40.0)
SKIN_RGB = np.array([0.87, 0.66, 0.52])
SLEEVE_RGB = np.array(
    [[0.16, 0.2, 0.32], [0.3, 0.3, 0.32], [0.42, 0.12, 0.12], [0.18, 0.3, 0.2], [0.7, 0.68, 0.62]]
)
FAR = 0.025  # beyond this from the surface the distance lattice keeps only a bound

Distance = Callable[[np.ndarray], np.ndarray]  # points (..., 3) → signed distance (...), positive outside
NONE, INNER, OUTER, STUCK = 0, 1, 2, 3  # how a phalanx met the object (see `close_digits`)


@dataclass(frozen=True)
class HandShape:
    """The digits of a right hand in the palm frame (forward, thumbward, normal); thumb first.

    Every digit has three phalanges. `curl` +1 bends towards the palm's normal (fingers), −1 the
    other way (the thumb, which opposes them). Closing takes each joint from `open_deg` towards
    `shut_deg`; `natural_deg`: the angle of a joint whose phalanx meets nothing on the way.
    """

    names: tuple[str, ...]
    base: np.ndarray  # (D, 3)
    lengths: np.ndarray  # (D, 3)
    radii: np.ndarray  # (D, 3)
    curl: np.ndarray  # (D,)
    tilt_deg: np.ndarray  # (D,) bending plane turned about forward, from the normal towards thumbward
    open_deg: np.ndarray  # (D, 3)
    shut_deg: np.ndarray  # (D, 3)
    natural_deg: np.ndarray  # (D, 3)


@dataclass(frozen=True)
class Pose:
    """Where the palm goes: its roll about x, offset along −normal, extra back-off and sideways shift."""

    roll_deg: float
    offset: float = 0.0
    extra: float = 0.0
    shift: float = 0.0

    def moved(self, name: str, step: float) -> Pose | None:
        """This pose with one parameter changed by step, or None if that leaves its limits."""
        value = round(getattr(self, name) + step, 4)
        lo, hi = LIMITS[name]
        return replace(self, **{name: value}) if lo - 1e-9 <= value <= hi + 1e-9 else None


@dataclass
class Placement:
    """A palm in H (axes as columns: forward, thumbward, normal; its centre) and the digits closed there."""

    pose: Pose
    back: float  # how far the palm moved along −x, extra included
    axes: np.ndarray
    centre: np.ndarray
    joints: np.ndarray  # (D, 4, 3): base, two inner joints, tip
    contacts: np.ndarray  # (D, 3) NONE / INNER / OUTER / STUCK per phalanx
    clearance: np.ndarray  # (D,) least distance from each digit's surface to the object's (< 0: inside)
    tip_gaps: np.ndarray  # (D,) distance from each fingertip's surface to the object's
    palm_clearance: float
    score: float = -np.inf


@dataclass
class HandModel:
    """The built hand: its mesh in H and where its parts are, for tests and ground truth."""

    mesh: trimesh.Trimesh
    shape: HandShape
    placement: Placement
    forearm_start: np.ndarray
    forearm_end: np.ndarray
    skin: np.ndarray  # (V,) bool: vertices coloured as skin (the rest is the sleeve)

    @property
    def tips(self) -> dict[str, np.ndarray]:
        """Fingertips (the far ends of the last phalanges' axes) by digit name."""
        return dict(zip(self.shape.names, self.placement.joints[:, -1], strict=True))


class Surface:
    """Signed distance to a watertight mesh, positive outside (open3d's raycasting scene).

    The search asks for many points close together, so by default distances are interpolated in a
    lattice whose nodes are computed when first needed; `exact` asks the mesh itself.
    """

    def __init__(self, mesh: trimesh.Trimesh | None, pitch: float = 0.004) -> None:
        self.scene = None
        if mesh is None:
            return
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)),
        )
        # No point of the surface is farther than this from a vertex: a cheap bound on distance.
        self.vertices = cKDTree(mesh.vertices)
        self.vertex_gap = 0.58 * float(mesh.edges_unique_length.max())
        # The lattice covers what a hand in H can reach round the grasp point.
        self.pitch = pitch
        self.origin = np.array([-0.12, -0.2, -0.2])
        self.nodes = np.full(
            np.ceil((np.array([0.22, 0.2, 0.2]) - self.origin) / pitch).astype(int) + 1, np.nan
        )

    def exact(self, points: np.ndarray) -> np.ndarray:
        """Signed distance at points (..., 3) from the mesh; +inf everywhere when there is no mesh."""
        points = np.asarray(points, np.float64)
        if self.scene is None:
            return np.full(points.shape[:-1], np.inf)
        flat = o3d.core.Tensor(points.reshape(-1, 3).astype(np.float32))
        # The sign comes from counting crossings along a ray; three rays outvote one that grazes an edge.
        distance = self.scene.compute_signed_distance(flat, nsamples=3).numpy()
        return distance.astype(np.float64).reshape(points.shape[:-1])

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Signed distance at points (..., 3), trilinear in the lattice (exact outside it)."""
        points = np.asarray(points, np.float64)
        if self.scene is None:
            return np.full(points.shape[:-1], np.inf)
        flat = points.reshape(-1, 3)
        u = (flat - self.origin) / self.pitch
        shape = np.array(self.nodes.shape)
        inside = np.all((u >= 0) & (u < shape - 1), axis=1)
        out = np.empty(len(flat))
        if not inside.all():
            out[~inside] = self.exact(flat[~inside])
            u = u[inside]
        cell = u.astype(np.int64)
        f = u - cell
        strides = np.array([shape[1] * shape[2], shape[2], 1])
        corners = (cell @ strides)[:, None] + _CORNERS @ strides  # (N, 8) flat node indices
        nodes = self.nodes.reshape(-1)
        values = nodes[corners]
        missing = np.isnan(values)
        if missing.any():
            todo = np.unique(corners[missing])
            ijk = np.stack(np.unravel_index(todo, self.nodes.shape), axis=1)
            nodes[todo] = self._node_values(self.origin + ijk * self.pitch)
            values = nodes[corners]
        wx, wy, wz = (np.stack([1.0 - f[:, i], f[:, i]], axis=1) for i in range(3))
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)
        out[inside] = np.einsum("ij,ij->i", w, values)
        return out.reshape(points.shape[:-1])

    def _node_values(self, points: np.ndarray) -> np.ndarray:
        """Exact distances near the surface; far from it only ±FAR, which is all the search needs."""
        reach = FAR + self.vertex_gap  # no vertex this near: the surface is at least FAR away
        near = self.vertices.query(points, distance_upper_bound=reach)[0] < reach
        out = np.empty(len(points))
        out[near] = self.exact(points[near])
        if not near.all():
            far = o3d.core.Tensor(points[~near].astype(np.float32))
            occupied = self.scene.compute_occupancy(far, nsamples=3).numpy()
            out[~near] = np.where(occupied > 0.5, -FAR, FAR)
        return out


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def hand_shape(rng: np.random.Generator) -> HandShape:
    """Thumb and four fingers, sized a little differently for each seed."""
    size = rng.uniform(0.95, 1.05)
    front = PALM_HALF[0] - 0.008  # knuckles sit just inside the palm's front edge
    # name, base (forward, thumbward, normal), phalanx lengths, radii
    digits = [
        ("thumb", (0.008, PALM_HALF[1] + 0.007, 0.009), (0.042, 0.031, 0.026), (0.0105, 0.0096, 0.0088)),
        ("index", (front, 0.027, 0.003), (0.044, 0.025, 0.019), (0.0086, 0.0081, 0.0076)),
        ("middle", (front + 0.002, 0.009, 0.003), (0.048, 0.028, 0.020), (0.0089, 0.0084, 0.0078)),
        ("ring", (front, -0.009, 0.003), (0.045, 0.026, 0.019), (0.0085, 0.0080, 0.0075)),
        ("little", (front - 0.006, -0.027, 0.003), (0.036, 0.021, 0.017), (0.0077, 0.0072, 0.0067)),
    ]
    # A thumb whose base touches nothing reaches across, so that its tip can close from the far side.
    natural = np.array([[-30.0, 20.0, 15.0]] + [[35.0, 45.0, 35.0]] * 4)
    return HandShape(
        names=tuple(d[0] for d in digits),
        base=np.array([d[1] for d in digits]),
        lengths=np.array([d[2] for d in digits]) * size * rng.uniform(0.97, 1.03, (5, 3)),
        radii=np.array([d[3] for d in digits]) * np.sqrt(size),
        curl=np.array([-1.0, 1.0, 1.0, 1.0, 1.0]),
        tilt_deg=np.array([THUMB_TILT_DEG, 0.0, 0.0, 0.0, 0.0]),
        # Later joints may give a little backwards, as a fingertip pressed on a flat surface does.
        open_deg=np.array([[-80.0, -30.0, -30.0]] + [[-5.0, -30.0, -30.0]] * 4),
        shut_deg=np.array([[30.0, 100.0, 100.0]] + [[95.0, 100.0, 100.0]] * 4),
        natural_deg=natural + rng.uniform(-5.0, 5.0, natural.shape),
    )


def palm_axes(roll_deg: float) -> np.ndarray:
    """Palm axes in H (columns: forward = +x, thumbward, normal), the normal rolled about x from +z."""
    roll = np.radians(roll_deg)
    forward = np.array([1.0, 0.0, 0.0])
    normal = np.array([0.0, -np.sin(roll), np.cos(roll)])
    # A right hand with its palm facing the normal has its thumb on the forward × normal side.
    return np.stack([forward, np.cross(forward, normal), normal], axis=1)


@functools.cache
def _unit_sphere(subdivisions: int) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions, 1.0)


def _superellipsoid(unit: np.ndarray) -> np.ndarray:
    # A rounded box: each coordinate of a unit-sphere point raised to a power below one and scaled.
    return PALM_HALF * np.sign(unit) * np.abs(unit) ** 0.6


def _clearances(
    distance: Distance,
    start: np.ndarray,
    headings: np.ndarray,
    length: np.ndarray,
    radius: np.ndarray,
    plane: np.ndarray,
    samples: int,
) -> np.ndarray:
    """Clearance (N, K) of one phalanx of N digits (from start (N, 3)) at each of K headings (N, K)."""
    t = np.linspace(0.0, 1.0, samples)[1:]  # the joint itself belongs to the previous phalanx
    direction = (
        np.cos(headings)[..., None] * plane[:, None, 0] + np.sin(headings)[..., None] * plane[:, None, 1]
    )
    points = start[:, None, None] + (length[:, None, None] * t)[..., None] * direction[:, :, None]
    return distance(points).min(axis=2) - radius[:, None]


def close_digits(
    distance: Distance,
    base: np.ndarray,
    plane: np.ndarray,
    hand: HandShape,
    digit: np.ndarray,
    steps: int,
    samples: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Close N digits (base (N, 3), plane (N, 2, 3): forward and bend; digit (N,): which of `hand`).

    Joint by joint from the base, a joint sweeps from open to shut and stops at the last free
    angle before its phalanx touches (INNER: the object is inside the curl). If it touches nothing
    it takes its natural angle (NONE). A phalanx already in the object when open closes until it
    comes free (OUTER: it rests on the object with its back) or, if it never does, takes its least
    bad angle (STUCK). Returns the joints (N, 4, 3) and the contact kinds (N, 3).
    """
    n = len(base)
    rows = np.arange(n)
    joints, heading, kinds = [base], np.zeros(n), np.zeros((n, 3), int)
    for j in range(3):
        length, radius = hand.lengths[digit, j], hand.radii[digit, j]
        lo = hand.open_deg[digit, j]
        hi = np.minimum(hand.shut_deg[digit, j], 190.0 - np.degrees(heading))  # never back into the palm
        hi = np.maximum(hi, lo)
        sweep = np.radians(lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, steps))
        c = _clearances(distance, joints[-1], heading[:, None] + sweep, length, radius, plane, samples)
        free = c > 0
        first_blocked, first_free = np.argmax(~free, axis=1), np.argmax(free, axis=1)
        opened = free[:, 0]
        touches = np.where(opened, (~free).any(axis=1), free.any(axis=1))
        # Each contact lies between a free angle and the blocked one next to it: look closer there.
        free_k = np.where(opened, first_blocked - 1, first_free)
        shut_k = np.maximum(np.where(opened, first_blocked, first_free - 1), 0)
        fine = np.linspace(sweep[rows, free_k], sweep[rows, shut_k], 7, axis=1)
        c_fine = _clearances(distance, joints[-1], heading[:, None] + fine, length, radius, plane, samples)
        last_free = np.maximum(np.argmax(c_fine <= 0, axis=1) - 1, 0)
        angle = np.where(touches, fine[rows, last_free], np.radians(hand.natural_deg[digit, j]))
        stuck = ~opened & ~touches
        angle = np.where(stuck, sweep[rows, np.argmax(c, axis=1)], angle)
        kinds[:, j] = np.select([stuck, touches & opened, touches], [STUCK, INNER, OUTER], NONE)
        heading = heading + angle
        step = np.cos(heading)[:, None] * plane[:, 0] + np.sin(heading)[:, None] * plane[:, 1]
        joints.append(joints[-1] + length[:, None] * step)
    return np.stack(joints, axis=1), kinds


def phalanx_clearances(
    distance: Distance, joints: np.ndarray, radii: np.ndarray, samples: int = 16
) -> np.ndarray:
    """Clearance (..., 3) of each phalanx (joints (..., 4, 3), radii (..., 3)) from the object."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    a, b = joints[..., :-1, None, :], joints[..., 1:, None, :]
    return distance(a + t * (b - a)).min(axis=-1) - radii


def back_off(distance: Distance, axes: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far (C,) to move palms (axes (C, 3, 3), centres (C, 3)) along −x to clear the object; the gaps."""
    points = centres[:, None] + _superellipsoid(_unit_sphere(2).vertices) @ axes.transpose(0, 2, 1)
    back = np.zeros(len(centres))
    for _ in range(12):
        gap = distance(points - back[:, None, None] * [1.0, 0.0, 0.0]).min(axis=1)
        todo = (gap < PALM_CLEARANCE - 1e-4) & (back < MAX_BACK_OFF)
        if not todo.any():
            break
        # The gap grows at most as fast as the palm moves, so this step never overshoots.
        back = np.where(todo, np.minimum(back + np.maximum(PALM_CLEARANCE - gap, 0.001), MAX_BACK_OFF), back)
    return back, gap


def place(distance: Distance, hand: HandShape, poses: list[Pose], fine: bool = False) -> list[Placement]:
    """Put the palm at each pose, back it off the object (and its extra), close the digits on it."""
    axes = np.stack([palm_axes(p.roll_deg) for p in poses])  # (C, 3, 3)
    offsets = np.array([[p.offset, p.shift, p.extra] for p in poses])
    centres = -offsets[:, :1] * axes[:, :, 2] + offsets[:, 1:2] * axes[:, :, 1]
    back, gaps = back_off(distance, axes, centres)
    back = back + offsets[:, 2]
    centres = centres - back[:, None] * [1.0, 0.0, 0.0]

    n_poses, n_digits = len(poses), len(hand.names)
    # Each digit's plane: forward, and the way it bends (the thumb's also across the palm, opposing).
    tilt = np.radians(hand.tilt_deg)[None, :, None]
    bend = hand.curl[None, :, None] * (
        np.cos(tilt) * axes[:, None, :, 2] + np.sin(tilt) * axes[:, None, :, 1]
    )  # (C, D, 3)
    forward = np.broadcast_to(axes[:, None, :, 0], bend.shape)
    plane = np.stack([forward, bend], axis=2).reshape(-1, 2, 3)
    base = (centres[:, None] + np.einsum("cij,dj->cdi", axes, hand.base)).reshape(-1, 3)
    digit = np.tile(np.arange(n_digits), n_poses)
    steps, samples = (28, 12) if fine else (12, 7)
    joints, kinds = close_digits(distance, base, plane, hand, digit, steps, samples)
    joints, kinds = joints.reshape(n_poses, n_digits, 4, 3), kinds.reshape(n_poses, n_digits, 3)
    clearance = phalanx_clearances(distance, joints, hand.radii[None])
    # A later joint can swing a phalanx away from where it touched; keep only contacts that remain.
    kinds = np.where((kinds == STUCK) | (clearance < TOUCH), kinds, NONE)
    tips = distance(joints[:, :, -1]) - hand.radii[None, :, -1]
    out = []
    for i, pose in enumerate(poses):
        p = Placement(
            pose,
            float(back[i]),
            axes[i],
            centres[i],
            joints[i],
            kinds[i],
            clearance[i].min(axis=1),
            tips[i],
            float(gaps[i]),
        )
        p.score = _score(p, hand)
        out.append(p)
    return out


def _score(p: Placement, hand: HandShape) -> float:
    """Digits wrapped round the object (touching inside their curl, tips most) count; entering it costs."""
    inner = p.contacts == INNER
    thumb = hand.curl < 0
    score = inner.sum() + 1.5 * inner[:, -1].sum() + 1.5 * inner[thumb].any(axis=1).sum()
    score += (p.tip_gaps < TIP_NEAR).sum()
    score -= (p.contacts == OUTER).sum()  # a digit lying on the object with its back is no grasp
    depth = max(-p.clearance.min(), -p.palm_clearance, 0.0)
    score -= 4000.0 * max(depth - 0.001, 0.0)  # each millimetre beyond the first costs two wrapped digits
    score += 0.3 * p.axes[2, 1]  # other things equal, thumb up, as people hold things
    pose = p.pose
    return float(score - 20.0 * p.back - 40.0 * pose.offset - 20.0 * abs(pose.shift))


def choose_placement(surface: Surface, hand: HandShape) -> Placement:
    """Try every roll at a few palm positions on the lattice, climb from the best of each, close finely."""
    tried: dict[Pose, Placement] = {}

    def evaluate(poses: list[Pose]) -> None:
        todo = [p for p in dict.fromkeys(poses) if p not in tried]
        if todo:
            tried.update(zip(todo, place(surface, hand, todo), strict=True))

    starts = [
        Pose(r, o, e, s) for r in ROLLS_DEG for o in START_OFFSETS for e in START_EXTRAS for s in START_SHIFTS
    ]
    evaluate(starts)
    # Climb from the best start of each roll: the best rolls' landscapes are narrow (a handle's hole).
    climbers = [
        max((tried[p] for p in starts if p.roll_deg == r), key=lambda p: p.score).pose for r in ROLLS_DEG
    ]
    for _ in range(3):
        # Small moves of the palm's offset, back-off and sideways shift, kept while they help.
        moves = {c: [m for k, s in STEPS.items() for d in (-s, s) if (m := c.moved(k, d))] for c in climbers}
        evaluate([m for ms in moves.values() for m in ms])
        better = [max(ms + [c], key=lambda m: tried[m].score) for c, ms in moves.items()]
        if better == climbers:
            break
        climbers = better
    # The lattice is a few millimetres coarse: close the best few again, finely, on the mesh itself.
    finalists = [p.pose for p in sorted(tried.values(), key=lambda p: p.score)[-FINALISTS:]]
    return max(place(surface.exact, hand, finalists, fine=True), key=lambda p: p.score)


def forearm_axis(distance: Distance, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Unit direction of the forearm from the wrist: back along −x and up, turned aside if it would hit."""
    jitter = rng.uniform(-4.0, 4.0)
    t = np.linspace(0.0, 1.0, 24)[:, None]
    radius = WRIST_SEMI[0] + (SLEEVE_END_SEMI[0] - WRIST_SEMI[0]) * t[:, 0]  # the larger semi-axis
    for tilt in FOREARM_TILTS_DEG:
        for yaw in FOREARM_YAWS_DEG:
            a, b = np.radians(tilt + jitter), np.radians(yaw)
            d = np.array([-np.cos(a) * np.cos(b), -np.cos(a) * np.sin(b), np.sin(a)])
            if (distance(start + FOREARM_LENGTH * t * d) - radius).min() > PALM_CLEARANCE:
                return d
    return d


def tube(
    p0: np.ndarray, p1: np.ndarray, semi0: tuple[float, float], semi1: tuple[float, float], across: np.ndarray
) -> trimesh.Trimesh:
    """A closed tapered tube of elliptic section from p0 to p1, its first semi-axis along `across`."""
    sections, rings = 28, 16
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    a = across - axis * (axis @ across)
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    t = np.linspace(0.0, 1.0, rings)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    semi_a = semi0[0] + (semi1[0] - semi0[0]) * t
    semi_b = semi0[1] + (semi1[1] - semi0[1]) * t
    ring = (
        (p0 + t * (p1 - p0))[:, None]
        + (semi_a * np.cos(phi))[..., None] * a
        + (semi_b * np.sin(phi))[..., None] * b
    )
    vertices = np.vstack([ring.reshape(-1, 3), p0, p1])
    i, k = np.meshgrid(np.arange(rings - 1), np.arange(sections), indexing="ij")
    q0, q1 = (i * sections + k).ravel(), (i * sections + (k + 1) % sections).ravel()
    side = np.concatenate([np.c_[q0, q1, q1 + sections], np.c_[q0, q1 + sections, q0 + sections]])
    k = np.arange(sections)
    cap0, cap1, last = rings * sections, rings * sections + 1, (rings - 1) * sections
    caps = np.concatenate(
        [
            np.c_[np.full(sections, cap0), (k + 1) % sections, k],
            np.c_[np.full(sections, cap1), last + k, last + (k + 1) % sections],
        ]
    )
    return trimesh.Trimesh(vertices, np.concatenate([side, caps]), process=False)


def capsule_between(p0: np.ndarray, p1: np.ndarray, radius: float) -> trimesh.Trimesh:
    """A capsule whose axis runs from p0 to p1."""
    length = float(np.linalg.norm(p1 - p0))
    m = trimesh.creation.capsule(height=length, radius=radius, count=[14, 10])
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], (p1 - p0) / length)
    T[:3, 3] = (p0 + p1) / 2
    m.apply_transform(T)
    return m


def palm_mesh(centre: np.ndarray, axes: np.ndarray) -> trimesh.Trimesh:
    """The palm: a rounded box 9 × 8 × 2.5 cm."""
    sphere = _unit_sphere(3)
    # The palm axes (forward, thumbward, normal) are left-handed: turn the faces to face outwards.
    faces = sphere.faces[:, ::-1] if np.linalg.det(axes) < 0 else sphere.faces.copy()
    return trimesh.Trimesh(centre + _superellipsoid(sphere.vertices) @ axes.T, faces, process=False)


def _rgba(rgb: np.ndarray) -> np.ndarray:
    return np.c_[(np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), np.full(len(rgb), 255, np.uint8)]


def _assemble(
    placement: Placement, hand: HandShape, distance: Distance, rng: np.random.Generator, seed: int
) -> tuple[trimesh.Trimesh, np.ndarray, np.ndarray, np.ndarray]:
    """Palm, phalanges and forearm as one coloured mesh, with the skin mask and the forearm's ends."""
    axes, centre = placement.axes, placement.centre
    skin_parts = [palm_mesh(centre, axes)]
    for joints, radii in zip(placement.joints, hand.radii, strict=True):
        skin_parts += [capsule_between(joints[j], joints[j + 1], radii[j]) for j in range(3)]
    wrist = centre - (PALM_HALF[0] - 0.012) * axes[:, 0]  # inside the palm's heel, so the two blend
    direction = forearm_axis(distance, wrist, rng)
    end = wrist + FOREARM_LENGTH * direction
    sleeve_at = rng.uniform(0.45, 0.6)
    cuff = wrist + sleeve_at * FOREARM_LENGTH * direction
    semi_cuff = tuple(s0 + sleeve_at * (s1 - s0) for s0, s1 in zip(WRIST_SEMI, ELBOW_SEMI, strict=True))
    skin_parts.append(tube(wrist, cuff + 0.01 * direction, WRIST_SEMI, semi_cuff, axes[:, 1]))
    # The sleeve is a little wider than the arm in it, so its cuff shows as a step.
    sleeve = tube(cuff, end, (semi_cuff[0] + 0.006, semi_cuff[1] + 0.006), SLEEVE_END_SEMI, axes[:, 1])

    skin = trimesh.util.concatenate(skin_parts)
    tone = SKIN_RGB * rng.uniform(0.82, 1.04) + rng.uniform(-0.02, 0.02, 3)
    skin_rgb = tone * (0.92 + 0.16 * value_noise(skin.vertices, 70.0, seed=seed))[:, None]
    cloth = SLEEVE_RGB[rng.integers(len(SLEEVE_RGB))]
    cloth_rgb = cloth * (0.85 + 0.3 * value_noise(sleeve.vertices, 250.0, seed=seed + 1))[:, None]
    mesh = trimesh.Trimesh(
        np.vstack([skin.vertices, sleeve.vertices]),
        np.vstack([skin.faces, sleeve.faces + len(skin.vertices)]),
        process=False,
    )
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=_rgba(np.vstack([skin_rgb, cloth_rgb])))
    is_skin = np.r_[np.ones(len(skin.vertices), bool), np.zeros(len(sleeve.vertices), bool)]
    return mesh, is_skin, wrist, end


def build_hand(source: trimesh.Trimesh | None, X_SH: np.ndarray | None = None, seed: int = 0) -> HandModel:
    """The hand holding `source` (in its own frame S) at X_SH, in H; a relaxed free hand if source is None."""
    if source is not None and X_SH is None:
        raise ValueError("a hand holding a source needs its pose X_SH")
    rng = np.random.default_rng(seed)
    hand = hand_shape(rng)
    if source is None:
        surface = Surface(None)
        # Relaxed: each joint at half its natural curl, the palm where the old hand had it.
        hand = replace(hand, natural_deg=0.5 * hand.natural_deg)
        placement = place(surface, hand, [Pose(0.0)], fine=True)[0]
    else:
        in_hand = source.copy()
        in_hand.apply_transform(np.linalg.inv(np.asarray(X_SH, np.float64)))
        surface = Surface(in_hand)
        placement = choose_placement(surface, hand)
    mesh, skin, start, end = _assemble(placement, hand, surface.exact, rng, seed)
    return HandModel(mesh, hand, placement, start, end, skin)


def grasp_hand_mesh(
    source: trimesh.Trimesh | None, X_SH: np.ndarray | None = None, seed: int = 0
) -> trimesh.Trimesh:
    """A skin-coloured hand and sleeved forearm in the hand frame H, wrapped round `source` held at X_SH."""
    return build_hand(source, X_SH, seed).mesh
