"""One task's scene: a table, the target standing on it, the source beside it, a Panda and a camera."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from spot_pipeline.camera import look_at
from spot_pipeline.geometry import invert, make_pose, pose_to_quat, transform_points
from spot_pipeline.sim.assets import TaskAssets
from spot_pipeline.sim.bodies import add_object, body_pose, light_urdf
from spot_pipeline.sim.camera import CameraConfig, SimCamera, intrinsics
from spot_pipeline.sim.grasp import riser_height
from spot_pipeline.sim.quiet import quiet_stdout
from spot_pipeline.sim.robot import URDF, MotionLimits, Panda

TABLE_HALF = (0.8, 0.8, 0.02)
FRAME_MARGIN_PX = 4  # the objects the camera frames lie at least this far inside its image
MAX_CAMERA_M = 2.0  # ... unless that takes it farther than this


@dataclass
class SceneConfig:
    """Physics, placement randomisation, robot and camera placement."""

    time_step: float = 1 / 240
    table_friction: float = 0.8
    object_friction: float = 1.0
    robot_distance_m: float = 0.5  # from the robot's base to the middle of the two objects
    placement_turn_rad: float = 0.3  # the source's start is turned about the target by up to this
    placement_shift_m: float = 0.02  # and moved by up to this
    source_yaw_rad: float = 0.3  # and turned about its own up axis by up to this
    camera_distance_m: float = 0.65
    camera_azimuth_deg: float = 60.0  # from straight opposite the robot towards the source–target line
    camera_elevation_deg: float = 45.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    limits: MotionLimits = field(default_factory=MotionLimits)


def upright(up_O: np.ndarray) -> np.ndarray:
    """(3, 3) a rotation taking the object-frame direction up_O to world +z."""
    rotation, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up_O])
    return rotation.as_matrix()


def start_turns(assets: TaskAssets, pick: int, limit: float) -> tuple[float, float]:
    """The turns (radians) about the target's up axis that keep demo `pick`'s start among the demos'
    starts (within `limit`): any turn where the target looks, or counts, the same all round (a vase, a
    mug poured into), otherwise only as far as the demos' own starts reach around the target."""
    if assets.symmetry.faced:
        return -limit, limit
    up = assets.up_T / np.linalg.norm(assets.up_T)
    across = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    p = assets.starts[:, :3, 3]
    azimuth = np.arctan2(p @ np.cross(up, across), p @ across)
    offsets = np.angle(np.exp(1j * (azimuth - azimuth[pick])))  # wrapped to (-π, π]
    return max(-limit, float(offsets.min())), min(limit, float(offsets.max()))


def _yaw(angle: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.0, angle]).as_matrix()


class Scene:
    """A PyBullet world (DIRECT mode) holding the task; table top at z = 0."""

    def __init__(
        self,
        assets: TaskAssets,
        rng: np.random.Generator,
        config: SceneConfig | None = None,
        asset_dir: Path | None = None,
        grasps: list | None = None,
    ) -> None:
        self.assets, self.config = assets, config or SceneConfig()
        self.client = pb.connect(pb.DIRECT)
        self.dt = self.config.time_step
        self.time = 0.0
        pb.setGravity(0, 0, -9.81, physicsClientId=self.client)
        pb.setTimeStep(self.dt, physicsClientId=self.client)
        pb.setPhysicsEngineParameter(numSolverIterations=80, physicsClientId=self.client)
        asset_dir = asset_dir or Path.home() / ".cache" / "spot-pipeline" / "sim"
        self.table = self._box(TABLE_HALF, [0.0, 0.0, -TABLE_HALF[2]], [0.62, 0.52, 0.42, 1.0])

        # The target stands as it stood in the demos (its up direction to +z), turned at random.
        R_WT = _yaw(rng.uniform(-np.pi, np.pi)) @ upright(assets.up_T)
        X_WT = make_pose(R_WT)
        X_WT[2, 3] = -transform_points(X_WT, assets.target.vertices)[:, 2].min()
        # The source starts where a demo's source started, relative to the target, jittered.
        pick = rng.integers(len(assets.starts))
        X_TS0 = assets.starts[pick]
        up_T = assets.up_T
        low, high = start_turns(assets, pick, self.config.placement_turn_rad)
        angle = low + (high - low) * (rng.uniform(-1, 1) + 1) / 2
        turn = make_pose(Rotation.from_rotvec(up_T * angle).as_matrix())
        shift = rng.uniform(-1, 1, 3) * self.config.placement_shift_m
        shift -= up_T * (shift @ up_T)
        X_TS = turn @ make_pose(t=shift) @ X_TS0
        up_S = X_TS[:3, :3].T @ up_T
        spin = Rotation.from_rotvec(up_S * rng.uniform(-1, 1) * self.config.source_yaw_rad).as_matrix()
        X_TS[:3, :3] = X_TS[:3, :3] @ spin
        X_WS = X_WT @ X_TS
        X_WS[2, 3] += -transform_points(X_WS, assets.source.vertices)[:, 2].min() + 0.002
        # A source no grasp can take off the table (a plate lying flat) starts on a riser under its foot.
        self.riser_W: np.ndarray | None = None  # (N, 3) points on the riser, for the grasp's clearance
        self.riser_m = riser_height(grasps, X_WS, assets.source) if grasps else 0.0
        if self.riser_m > 0:
            self.riser_W = self._riser(transform_points(X_WS, assets.source.vertices), self.riser_m)
            X_WS[2, 3] += self.riser_m
        with quiet_stdout():
            self.target = add_object(self.client, assets.target, X_WT, asset_dir, dynamic=False)
            self.source = add_object(
                self.client,
                assets.source,
                X_WS,
                asset_dir,
                dynamic=True,
                friction=self.config.object_friction,
            )
        pb.changeDynamics(
            self.target, -1, lateralFriction=self.config.object_friction, physicsClientId=self.client
        )

        # The robot faces the middle of the two objects from the side away from the camera.
        middle = (X_WS[:3, 3] + X_WT[:3, 3]) / 2
        middle[2] = 0.0
        across = X_WS[:3, 3] - X_WT[:3, 3]
        across[2] = 0.0
        across /= max(np.linalg.norm(across), 1e-9)
        side = np.cross([0.0, 0.0, 1.0], across)
        if rng.random() < 0.5:
            side = -side
        self._middle, self._across = middle, across
        # Every vertex of both objects as they start (the source on its riser): the camera frames them all.
        self._vertices_W = np.concatenate(
            [transform_points(X_WS, assets.source.vertices), transform_points(X_WT, assets.target.vertices)]
        )
        self.robot = Panda(self.client, self._base(side), self.config.limits, light_urdf(URDF, asset_dir))
        self._face(side, move=False)

    def _base(self, side: np.ndarray) -> np.ndarray:
        return make_pose(
            _yaw(np.arctan2(side[1], side[0])), self._middle - side * self.config.robot_distance_m
        )

    def _face(self, side: np.ndarray, move: bool = True) -> None:
        """Put the robot on one side of the source–target line and the camera opposite it."""
        self.side = side
        middle = self._middle
        if move:
            q, t = pose_to_quat(self._base(side))
            pb.resetBasePositionAndOrientation(
                self.robot.body, t.tolist(), q.tolist(), physicsClientId=self.client
            )
        elevation = np.radians(self.config.camera_elevation_deg)
        azimuth = np.radians(self.config.camera_azimuth_deg)
        view = np.cos(azimuth) * side + np.sin(azimuth) * self._across
        centre = middle + [0, 0, 0.06]
        direction = view * np.cos(elevation) + [0, 0, np.sin(elevation)]
        distance = self.config.camera_distance_m
        # Farther back where both objects would not be in view as they start: an oven cut off by the
        # image's corner was registered 20 cm and 90° off.
        X_WC = look_at(middle + distance * direction, centre, np.array([0.0, 0, 1]))
        while not self._in_view(X_WC) and distance <= MAX_CAMERA_M:
            distance *= 1.05
            X_WC = look_at(middle + distance * direction, centre, np.array([0.0, 0, 1]))
        self.camera = SimCamera(self.client, X_WC, self.config.camera)

    def _in_view(self, X_WC: np.ndarray) -> bool:
        """Whether every vertex of both objects, as they start, projects FRAME_MARGIN_PX inside the image
        of a camera at X_WC."""
        c = self.config.camera
        p_C = transform_points(invert(X_WC), self._vertices_W)  # (N, 3)
        if (p_C[:, 2] <= 0).any():
            return False
        uv = p_C @ intrinsics(c.width, c.height, c.fov_y_deg).T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (uv >= FRAME_MARGIN_PX) & (uv <= np.array([c.width, c.height]) - 1 - FRAME_MARGIN_PX)
        return bool(inside.all())

    def switch_sides(self) -> None:
        """Move the robot (and the camera) to the other side of the source–target line."""
        self._face(-self.side)

    def _riser(self, vertices_W: np.ndarray, height: float) -> np.ndarray:
        """A cylinder under the source's foot, narrower than it; returns points on its surface (N, 3)."""
        foot = vertices_W[vertices_W[:, 2] < vertices_W[:, 2].min() + 0.003, :2]
        centre = (foot.min(axis=0) + foot.max(axis=0)) / 2
        radius = 0.6 * float(np.min(foot.max(axis=0) - foot.min(axis=0))) / 2
        c = self.client
        body = pb.createMultiBody(
            0,
            pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c),
            pb.createVisualShape(
                pb.GEOM_CYLINDER,
                radius=radius,
                length=height,
                rgbaColor=[0.3, 0.3, 0.32, 1],
                physicsClientId=c,
            ),
            basePosition=[*centre, height / 2],
            physicsClientId=c,
        )
        pb.changeDynamics(body, -1, lateralFriction=self.config.table_friction, physicsClientId=c)
        angles = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        side = [np.c_[centre + radius * ring, np.full(len(ring), z)] for z in np.linspace(0, height, 8)]
        top = [np.c_[centre + f * radius * ring, np.full(len(ring), height)] for f in (0.0, 0.5)]
        return np.concatenate(side + top)

    def _box(self, half, position, rgba) -> int:
        c = self.client
        body = pb.createMultiBody(
            0,
            pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c),
            pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c),
            basePosition=position,
            physicsClientId=c,
        )
        pb.changeDynamics(body, -1, lateralFriction=self.config.table_friction, physicsClientId=c)
        return body

    def step(self) -> None:
        """Advance the physics by one time step."""
        pb.stepSimulation(physicsClientId=self.client)
        self.time += self.dt

    def settle(self, seconds: float, step=None) -> None:
        """Let the world come to rest, the robot holding its joints."""
        joints = self.robot.joints()
        for _ in range(int(seconds / self.dt)):
            self.robot.hold(joints)
            (step or self.step)()

    def target_push(self) -> np.ndarray:
        """(3,) the contact force (N, world) of the target on the source, as the last tick left it."""
        contacts = pb.getContactPoints(bodyA=self.source, bodyB=self.target, physicsClientId=self.client)
        # Each contact's normal points from the target (B) to the source (A).
        return sum((np.asarray(c[7]) * c[9] for c in contacts), np.zeros(3))

    def X_WS(self) -> np.ndarray:
        """True source pose."""
        return body_pose(self.client, self.source)

    def X_WT(self) -> np.ndarray:
        """True target pose."""
        return body_pose(self.client, self.target)

    def X_TS(self) -> np.ndarray:
        """True source-in-target pose."""
        return invert(self.X_WT()) @ self.X_WS()

    def close(self) -> None:
        """Disconnect the physics client."""
        pb.disconnect(physicsClientId=self.client)
