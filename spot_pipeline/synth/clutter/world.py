"""A pybullet world for settling clutter: a table plane and convex-hull bodies, stepped until at rest."""

from __future__ import annotations

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import make_pose, transform_points
from spot_pipeline.synth.meshes import ObjectModel

# Physics. Household objects weigh about 0.3–1 g/cm³ (a full can ~0.8, a cereal box ~0.3).
DENSITY = 600.0  # kg/m³
FRICTION = 0.6  # cardboard, glaze, wood: 0.4–0.7
ROLLING_FRICTION = 5e-4  # lets a can on its side stop rolling, as a real one does on wood
SPINNING_FRICTION = 1e-3
COLLISION_MARGIN = 1e-4  # Bullet's default 1 mm would leave a 2 mm gap between objects at rest
TIME_STEP = 1 / 240
REST_SPEED = 1e-3  # m/s
REST_SPIN = np.radians(1.0)  # rad/s
REST_HOLD_S = 0.2  # at rest for this long
SETTLE_LIMIT_S = 6.0  # simulated seconds before an arrangement is given up
LIFT = 1e-3  # objects start this far above what they will rest on

CONTACT_M = 2e-3  # closer than this: in contact


class World:
    """A pybullet world of its own (DIRECT, no GUI): a table plane and convex-hull bodies."""

    def __init__(self) -> None:
        self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setTimeStep(TIME_STEP, physicsClientId=self.client)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.client)
        self.table = p.createMultiBody(0, plane, physicsClientId=self.client)
        self._surface(self.table)
        self.bodies: dict[str, int] = {}
        self.hulls: dict[str, trimesh.Trimesh] = {}

    def close(self) -> None:
        """Disconnect the client."""
        p.disconnect(physicsClientId=self.client)

    def _surface(self, body: int) -> None:
        p.changeDynamics(
            body,
            -1,
            lateralFriction=FRICTION,
            rollingFriction=ROLLING_FRICTION,
            spinningFriction=SPINNING_FRICTION,
            restitution=0.0,
            collisionMargin=COLLISION_MARGIN,
            physicsClientId=self.client,
        )

    def add(self, name: str, model: ObjectModel, R: np.ndarray) -> None:
        """A body for the object, turned by R, resting LIFT above the table at the origin."""
        hull = model.mesh.convex_hull
        com = hull.center_mass
        # The body's frame is the hull's centre of mass, so pybullet's inertia is about the right point.
        shape = p.createCollisionShape(
            p.GEOM_MESH, vertices=(hull.vertices - com).tolist(), physicsClientId=self.client
        )
        body = p.createMultiBody(DENSITY * hull.volume, shape, physicsClientId=self.client)
        self._surface(body)
        self.bodies[name], self.hulls[name] = body, hull
        self.set_pose(name, make_pose(R, [0, 0, LIFT - (hull.vertices @ R.T)[:, 2].min()]))

    def remove(self, name: str) -> None:
        """Take a body out of the world."""
        p.removeBody(self.bodies.pop(name), physicsClientId=self.client)
        self.hulls.pop(name)

    def pose(self, name: str) -> np.ndarray:
        """X_TabO of an object (its mesh frame, not the body's)."""
        position, quaternion = p.getBasePositionAndOrientation(self.bodies[name], physicsClientId=self.client)
        X_TabB = make_pose(Rotation.from_quat(quaternion).as_matrix(), position)
        return X_TabB @ make_pose(None, -self.hulls[name].center_mass)

    def set_pose(self, name: str, X_TabO: np.ndarray) -> None:
        """Put an object at X_TabO, at rest."""
        X_TabB = X_TabO @ make_pose(None, self.hulls[name].center_mass)
        quaternion = Rotation.from_matrix(X_TabB[:3, :3]).as_quat()
        body = self.bodies[name]
        p.resetBasePositionAndOrientation(body, X_TabB[:3, 3], quaternion, physicsClientId=self.client)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def move(self, name: str, offset: np.ndarray) -> None:
        """Translate an object."""
        X = self.pose(name)
        X[:3, 3] += offset
        self.set_pose(name, X)

    def hull_points(self, name: str) -> np.ndarray:
        """The hull's vertices on the table (N, 3)."""
        return transform_points(self.pose(name), self.hulls[name].vertices)

    def gap(self, name: str, others: list[str], within: float = 1.0) -> float:
        """Closest distance between the object's hull and the others' (negative: penetration)."""
        best = within
        for other in others:
            points = p.getClosestPoints(
                self.bodies[name], self.bodies[other], within, physicsClientId=self.client
            )
            best = min([best, *(pt[8] for pt in points)])
        return best

    def slide(self, name: str, direction: np.ndarray, others: list[str], gap: float = 3e-4) -> str | None:
        """Move an object along a horizontal direction until it meets one of the others; which one."""
        travelled = 0.0
        while travelled < 0.8:
            gaps = {o: self.gap(name, [o]) for o in others}
            nearest = min(gaps, key=gaps.get)
            if gaps[nearest] <= 2 * gap:
                return nearest
            # Moving by the Euclidean gap never overshoots: contact along the direction is at least as far.
            step = gaps[nearest] - gap
            self.move(name, direction * step)
            travelled += step
        return None

    def settle(self) -> float | None:
        """Step until every body is at rest; the simulated seconds it took, None past the limit."""
        steps_per_check = 12
        needed = int(np.ceil(REST_HOLD_S / (steps_per_check * TIME_STEP)))
        calm, t = 0, 0.0
        while t < SETTLE_LIMIT_S:
            for _ in range(steps_per_check):
                p.stepSimulation(physicsClientId=self.client)
            t += steps_per_check * TIME_STEP
            calm = calm + 1 if self._at_rest() else 0
            if calm >= needed:
                return t
        return None

    def _at_rest(self) -> bool:
        for body in self.bodies.values():
            linear, angular = p.getBaseVelocity(body, physicsClientId=self.client)
            if np.linalg.norm(linear) > REST_SPEED or np.linalg.norm(angular) > REST_SPIN:
                return False
        return True

    def near_pairs(self) -> list[tuple[str, str]]:
        """Pairs of objects whose hulls come within CONTACT_M: the only ones whose meshes can touch."""
        names = list(self.bodies)
        return [
            (a, b)
            for i, a in enumerate(names)
            for b in names[i + 1 :]
            if self.gap(a, [b], within=2 * CONTACT_M) <= CONTACT_M
        ]

    def penetration(self) -> float:
        """The deepest overlap between any two objects' hulls (metres, ≥ 0)."""
        names = list(self.bodies)
        deepest = 0.0
        for i, a in enumerate(names):
            for b in names[i + 1 :]:
                deepest = max(deepest, -self.gap(a, [b], within=0.0))
        return deepest
