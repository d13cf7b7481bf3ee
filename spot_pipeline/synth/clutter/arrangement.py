"""Clutter arrangements: which object plays which part, where it starts, how it settles, and the checks.

An arrangement is built in a `World` (support, partner and leaner; a stack; lying and free objects),
simulated until at rest and kept only when every requested situation is still there. Contacts are
then measured on the real meshes, not the hulls the simulation used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import make_pose
from spot_pipeline.render import raycasting_scene
from spot_pipeline.synth.clutter.config import ClutterConfig, minimum_objects
from spot_pipeline.synth.clutter.world import CONTACT_M, LIFT, World
from spot_pipeline.synth.distractors import DISTRACTORS
from spot_pipeline.synth.meshes import OBJECTS, ObjectModel

# Which objects may play which part; YCB names are used where spot_pipeline.synth.ycb can load them.
SUPPORTS = ("cereal_box", "003_cracker_box")  # tall, flat-faced: something leans on it
LEANERS = ("tea_box", "soda_can", "005_tomato_soup_can")  # shorter than a support when tilted
PARTNERS = ("jar", "mug", "025_mug", "tea_box", "soda_can", "kettle")  # side by side with a support
BASES = ("book", "tea_box")  # flat tops to stack on
TOPS = ("plate", "tea_box", "025_mug", "024_bowl", "coaster", "mug", "soda_can")
SMALL_TOPS = ("tea_box", "025_mug", "coaster", "mug", "soda_can")  # fit beside a support
LYING = ("bottle", "soda_can", "005_tomato_soup_can", "006_mustard_bottle", "tea_box", "cereal_box")
FREE = ("mug", "kettle", "plant", "vase", "024_bowl", "025_mug", "jar", "006_mustard_bottle", "plate")

# Geometry of an arrangement.
LEAN_PAST_DEG = (6.0, 14.0)  # beyond tipping: it rests on the support, with little push, so friction holds it
CLEARANCE_M = 0.015  # between groups that should not touch
SPREAD_M = (0.1, 0.24)  # group distances from the cluster's centre
TABLE_KEEP = (0.55, 0.4)  # |x|, |y| limits of object centres on the 1.6 × 1.2 m table
MAX_PENETRATION_M = 2e-3
UPRIGHT_DEG = 10.0
LYING_DEG = 12.0  # from 90°
ATTEMPTS = 30


@dataclass
class Placement:
    """One object of the arrangement, settled."""

    name: str
    model: ObjectModel
    tag: str  # touching, leaning, stacked, lying or upright
    on: str  # what it leans on, rests on or stands beside; "table" for lying and upright objects
    X_TabO: np.ndarray = field(default_factory=lambda: np.eye(4))  # pose on the table (z up, metres)


@dataclass
class Arrangement:
    """A settled arrangement and how it came about."""

    placements: list[Placement]
    settle_s: float  # simulated seconds until everything was at rest
    attempts: int  # arrangements sampled until one passed the checks
    near: list[tuple[str, str]] = field(default_factory=list)  # pairs whose hulls come within CONTACT_M


# --- objects ----------------------------------------------------------------------------------------


class Library:
    """Object models by name, built once: procedural objects, distractors and YCB where available."""

    def __init__(self) -> None:
        self.builders = {**OBJECTS, **DISTRACTORS}
        self.builders.pop("oven")  # 40 cm: a kitchen appliance, not table clutter
        try:
            from spot_pipeline.synth.ycb import load_ycb, ycb_names

            self.builders.update({n: (lambda n=n: load_ycb(n)) for n in ycb_names()})
        except (ImportError, OSError):
            pass  # no YCB meshes installed: the procedural objects alone
        self.models: dict[str, ObjectModel] = {}

    def has(self, name: str) -> bool:
        """Whether the object can be built."""
        return name in self.builders

    def get(self, name: str) -> ObjectModel:
        """The model of a named object."""
        if name not in self.models:
            self.models[name] = self.builders[name]()
        return self.models[name]


def _plan(rng: np.random.Generator, config: ClutterConfig, library: Library) -> dict[str, list[str]]:
    """Which object plays which part: support, partner, leaner, base, top, lying, free."""
    wanted = set(config.arrangements)
    used: set[str] = set()

    def pick(pool: tuple[str, ...]) -> str:
        names = [n for n in pool if library.has(n) and n not in used]
        if not names:
            names = [n for n in FREE + PARTNERS if library.has(n) and n not in used]
        name = str(rng.choice(names))
        used.add(name)
        return name

    plan: dict[str, list[str]] = {}
    if wanted & {"touching", "leaning"}:
        plan["support"] = [pick(SUPPORTS)]
    spare = config.objects - minimum_objects(config.arrangements)
    shared = {"touching", "stacked"} <= wanted and spare == 0  # the partner is the base
    if "touching" in wanted:
        plan["partner"] = [pick(BASES if shared else PARTNERS)]
    if "leaning" in wanted:
        plan["leaner"] = [pick(LEANERS)]
    if "stacked" in wanted:
        plan["base"] = plan["partner"] if shared else [pick(BASES)]
        plan["top"] = [pick(SMALL_TOPS if shared else TOPS)]
    if "lying" in wanted:
        plan["lying"] = [pick(LYING)]
    placed = len(used)
    plan["free"] = [pick(FREE) for _ in range(config.objects - placed)]
    return plan


# --- building an arrangement ------------------------------------------------------------------------


def _yaw(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0, 0, angle]).as_matrix()


def _place_at(world: World, name: str, xy: np.ndarray) -> None:
    X = world.pose(name)
    X[:2, 3] = xy
    world.set_pose(name, X)


def _cluster(world: World, rng, library: Library, plan: dict, items: dict) -> bool:
    """A support, something side by side with it and something leaning on it."""
    support = plan["support"][0]
    yaw = rng.uniform(-np.pi, np.pi)
    world.add(support, library.get(support), _yaw(yaw))
    _place_at(world, support, rng.uniform(-0.04, 0.04, 2))
    items[support] = ("upright", "table")
    centre = world.pose(support)[:2, 3]
    ex, ey = _yaw(yaw)[:2, 0], _yaw(yaw)[:2, 1]
    lean_side, partner_side = rng.choice([-1.0, 1.0], 2)
    if "partner" in plan:
        partner = plan["partner"][0]
        turn = rng.choice([0.0, np.pi / 2]) + rng.uniform(-0.15, 0.15)
        world.add(partner, library.get(partner), _yaw(yaw + turn))
        # Off-centre away from the leaning side, so the two do not meet.
        _place_at(world, partner, centre + ey * partner_side * 0.4 - ex * lean_side * rng.uniform(0, 0.03))
        if world.slide(partner, np.r_[-ey * partner_side, 0], [support]) != support:
            return False
        items[partner] = ("touching", support)
        items[support] = ("touching", partner)
    if "leaner" in plan:
        leaner = plan["leaner"][0]
        towards = np.r_[-ex * lean_side, 0.0]  # from the leaner to the support
        # Box faces parallel to the support's face: a box leans flat against it.
        turn = _yaw(yaw + rng.integers(4) * np.pi / 2)
        model = library.get(leaner)
        angle = tipping_deg(model, turn.T @ towards) + rng.uniform(*LEAN_PAST_DEG)
        tilt = Rotation.from_rotvec(np.cross([0, 0, 1], towards) * np.radians(angle))
        world.add(leaner, model, tilt.as_matrix() @ turn)
        _place_at(world, leaner, centre + ex * lean_side * 0.45)
        others = [n for n in world.bodies if n != leaner]
        if world.slide(leaner, towards, others) != support:
            return False
        items[leaner] = ("leaning", support)
    return True


def tipping_deg(model: ObjectModel, direction_O: np.ndarray) -> float:
    """The tilt towards a horizontal direction (object frame) past which an object does not stand back up."""
    hull = model.mesh.convex_hull
    com = hull.center_mass
    base = hull.vertices[hull.vertices[:, 2] < 2e-3]  # the footprint it pivots on
    u = direction_O[:2] / np.linalg.norm(direction_O[:2])
    edge = float(((base[:, :2] - com[:2]) @ u).max())  # pivot edge, horizontally from the centre of mass
    return float(np.degrees(np.arctan2(edge, com[2])))


def _spot(world: World, rng, name: str, centre: np.ndarray) -> bool:
    """Put an object at a free spot near the centre, clear of everything placed."""
    others = [n for n in world.bodies if n != name]
    for _ in range(80):
        angle, distance = rng.uniform(0, 2 * np.pi), rng.uniform(*SPREAD_M)
        xy = centre + distance * np.array([np.cos(angle), np.sin(angle)])
        if np.any(np.abs(xy) > TABLE_KEEP):
            continue
        _place_at(world, name, xy)
        if not others or world.gap(name, others, within=CLEARANCE_M) >= CLEARANCE_M:
            return True
    return False


def _stack(world: World, rng, library: Library, plan: dict, items: dict, centre: np.ndarray) -> bool:
    """A top resting on a base (the base may be the support's partner, already placed)."""
    base, top = plan["base"][0], plan["top"][0]
    if base not in world.bodies:
        world.add(base, library.get(base), _yaw(rng.uniform(-np.pi, np.pi)))
        if not _spot(world, rng, base, centre):
            return False
        items[base] = ("upright", "table")
    world.add(top, library.get(top), _yaw(rng.uniform(-np.pi, np.pi)))
    base_points = world.hull_points(base)
    lo, hi = base_points[:, :2].min(axis=0), base_points[:, :2].max(axis=0)
    others = [n for n in world.bodies if n not in (base, top)]
    for _ in range(20):
        # Near the middle of the base, so the top's weight stays over it.
        xy = (lo + hi) / 2 + rng.uniform(-0.2, 0.2, 2) * (hi - lo) / 2
        world.set_pose(top, make_pose(_yaw(rng.uniform(-np.pi, np.pi)), world.pose(top)[:3, 3]))
        _place_at(world, top, xy)
        world.move(top, [0, 0, base_points[:, 2].max() + 2 * LIFT - world.hull_points(top)[:, 2].min()])
        if not others or world.gap(top, others, within=0.01) > 3e-3:
            items[top] = ("stacked", base)
            return True
    return False


def _build(world: World, rng, library: Library, plan: dict) -> dict[str, tuple[str, str]] | None:
    """Place every object near where it will rest; None when the layout does not fit."""
    items: dict[str, tuple[str, str]] = {}
    if "support" in plan and not _cluster(world, rng, library, plan, items):
        return None
    centre = world.pose(plan["support"][0])[:2, 3] if "support" in plan else np.zeros(2)
    if "top" in plan and not _stack(world, rng, library, plan, items, centre):
        return None
    for role, tag in (("lying", "lying"), ("free", "upright")):
        for name in plan.get(role, []):
            R = _yaw(rng.uniform(-np.pi, np.pi))
            if role == "lying":
                axis = np.eye(3)[rng.integers(2)]  # on its side about x or y
                R = R @ Rotation.from_rotvec(axis * np.pi / 2).as_matrix()
            world.add(name, library.get(name), R)
            if not _spot(world, rng, name, centre):
                return None
            items[name] = (tag, "table")
    return items


def tilt_deg(X_TabO: np.ndarray) -> float:
    """Angle between an object's z axis and the table's normal, degrees."""
    return float(np.degrees(np.arccos(np.clip(X_TabO[2, 2], -1.0, 1.0))))


def _valid(world: World, items: dict[str, tuple[str, str]]) -> bool:
    """Whether the settled scene still shows what was built, on the table and without overlaps."""
    if world.penetration() > MAX_PENETRATION_M:
        return False
    for name, (tag, on) in items.items():
        points = world.hull_points(name)
        X = world.pose(name)
        if points[:, 2].min() < -MAX_PENETRATION_M or np.any(np.abs(X[:2, 3]) > TABLE_KEEP):
            return False
        tilt = tilt_deg(X)
        if tag == "leaning":
            ok = 10.0 <= tilt <= 80.0
        elif tag == "lying":
            ok = abs(tilt - 90.0) <= LYING_DEG
        elif tag == "stacked":
            ok = tilt <= UPRIGHT_DEG and points[:, 2].min() >= 0.01
        else:
            ok = tilt <= UPRIGHT_DEG
        if on != "table" and world.gap(name, [on], within=0.01) > CONTACT_M / 2:
            ok = False
        if not ok:
            return False
    return True


def arrange(config: ClutterConfig, library: Library | None = None, variant: int = 0) -> Arrangement:
    """Sample, simulate and check arrangements until one holds every requested situation."""
    library = library or Library()
    rng = np.random.default_rng([config.seed, 1, variant])
    for attempt in range(1, ATTEMPTS + 1):
        plan = _plan(rng, config, library)
        world = World()
        try:
            items = _build(world, rng, library, plan)
            settle_s = world.settle() if items is not None else None
            if settle_s is None or not _valid(world, items):
                continue
            placements = [
                Placement(name, library.get(name), tag, on, world.pose(name))
                for name, (tag, on) in items.items()
            ]
            return Arrangement(placements, settle_s, attempt, world.near_pairs())
        finally:
            world.close()
    raise RuntimeError(f"no valid clutter arrangement in {ATTEMPTS} attempts (seed {config.seed})")


# --- contacts on the real meshes ---------------------------------------------------------------------


def posed_mesh(placement: Placement) -> trimesh.Trimesh:
    """The object's mesh on the table."""
    mesh = placement.model.mesh.copy()
    mesh.apply_transform(placement.X_TabO)
    return mesh


def mesh_gap(a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = 4000) -> tuple[float, float]:
    """(closest distance, deepest penetration) between two watertight meshes, from their surface points."""
    gap, depth = np.inf, 0.0
    for one, other in ((a, b), (b, a)):
        lo, hi = other.bounds[0] - 0.005, other.bounds[1] + 0.005
        points = np.vstack([one.vertices, trimesh.sample.sample_surface(one, samples, seed=0)[0]])
        points = points[np.all((points >= lo) & (points <= hi), axis=1)]
        if not len(points):
            continue
        scene = raycasting_scene(other.vertices, other.faces)
        signed = scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
        gap = min(gap, float(np.maximum(signed, 0).min()))  # open3d: negative inside
        depth = max(depth, float(-signed.min()))
    return gap, depth


def contacts(arrangement: Arrangement) -> dict[str, list[str]]:
    """Per object, the others its mesh comes within CONTACT_M of (meshes lie inside their hulls, so
    only pairs whose hulls are that close need measuring)."""
    placements = {pl.name: pl for pl in arrangement.placements}
    out: dict[str, list[str]] = {name: [] for name in placements}
    for a, b in arrangement.near:
        if mesh_gap(posed_mesh(placements[a]), posed_mesh(placements[b]))[0] <= CONTACT_M:
            out[a].append(b)
            out[b].append(a)
    return out
