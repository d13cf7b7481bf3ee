"""The Franka Panda of pybullet_data: IK within joint limits, speed-limited motion, the gripper."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb
import pybullet_data

from spot_pipeline.geometry import interpolate, pose_from_quat, pose_to_quat, rotation_distance

ARM = tuple(range(7))
FINGERS = (9, 10)
GRASP_LINK = 11  # panda_grasptarget: z out of the fingers, the fingers closing along y
REACH_M, REACH_RAD = 0.01, 0.1  # a planned gripper pose counts as reached this close
REST = np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785])
FINGER_MAX_M = 0.04  # each finger: the gripper opens to 8 cm
URDF = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


@dataclass
class MotionLimits:
    """How fast the gripper moves through Cartesian space and how hard the joints push."""

    speed_m_s: float = 0.2
    turn_rad_s: float = 0.6
    joint_speed_rad_s: float = 1.5
    arm_force_n: float = 240.0
    grip_force_n: float = 60.0
    # Compliance: pressed by what the held object meets, the gripper gives way at this many metres per
    # second per newton, never faster than yield_speed_m_s nor farther than yield_m in a move. A stiff
    # arm drove a pot lowered 5 mm off its vase's axis on into the wall and the floor of the bore,
    # where it turned in the fingers and wedged.
    yield_m_s_per_n: float = 0.01
    yield_speed_m_s: float = 0.3
    yield_m: float = 0.02


class Panda:
    """A fixed-base Panda at X_WB; `step` advances the world (the caller's, so cameras can watch)."""

    def __init__(
        self, client: int, X_WB: np.ndarray, limits: MotionLimits | None = None, urdf: Path = URDF
    ) -> None:
        self.client, self.limits = client, limits or MotionLimits()
        q, t = pose_to_quat(X_WB)
        self.body = pb.loadURDF(
            str(urdf),
            t.tolist(),
            q.tolist(),
            useFixedBase=True,
            flags=pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
            physicsClientId=client,
        )
        info = [pb.getJointInfo(self.body, j, physicsClientId=client) for j in ARM]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        for j, q0 in zip(ARM, REST, strict=True):
            pb.resetJointState(self.body, j, q0, physicsClientId=client)
        for j in FINGERS:
            pb.resetJointState(self.body, j, FINGER_MAX_M, physicsClientId=client)
            pb.changeDynamics(
                self.body,
                j,
                lateralFriction=1.5,
                spinningFriction=0.1,
                frictionAnchor=True,
                physicsClientId=client,
            )
        self.finger_target = FINGER_MAX_M
        self.hold(self.joints())

    # --- state -----------------------------------------------------------------------------------

    def joints(self) -> np.ndarray:
        """(7,) arm joint angles."""
        return np.array([s[0] for s in pb.getJointStates(self.body, ARM, physicsClientId=self.client)])

    def X_WE(self) -> np.ndarray:
        """(4, 4) the gripper frame (between the fingertips) in the world."""
        state = pb.getLinkState(
            self.body, GRASP_LINK, computeForwardKinematics=True, physicsClientId=self.client
        )
        return pose_from_quat(np.array(state[5]), np.array(state[4]))

    def opening(self) -> float:
        """Distance between the fingers (m)."""
        return float(sum(s[0] for s in pb.getJointStates(self.body, FINGERS, physicsClientId=self.client)))

    # --- kinematics ------------------------------------------------------------------------------

    def ik(self, X_WE: np.ndarray, iterations: int = 60) -> np.ndarray:
        """(7,) joint angles within limits for a gripper pose, solved from the current ones."""
        q, t = pose_to_quat(X_WE)
        solution = pb.calculateInverseKinematics(
            self.body,
            GRASP_LINK,
            t.tolist(),
            q.tolist(),
            lowerLimits=self.lower.tolist(),
            upperLimits=self.upper.tolist(),
            jointRanges=(self.upper - self.lower).tolist(),
            restPoses=self.joints().tolist(),
            maxNumIterations=iterations,
            residualThreshold=1e-5,
            physicsClientId=self.client,
        )
        return np.clip(np.array(solution[:7]), self.lower, self.upper)

    def path_reach_error(self, X_WEs: np.ndarray, avoid: tuple[int, ...] = ()) -> tuple[float, float]:
        """The worst miss (m, rad) of the IK along gripper poses (N, 4, 4) visited in turn, each solved
        from the one before as the arm would move; infinite where the arm (the hand aside) would pass
        through one of the bodies `avoid`. Moves the joints there and back, so it is for planning
        between physics steps, not during them."""
        saved = self.joints()
        worst_m = worst_rad = 0.0
        for X_WE in X_WEs:
            for _ in range(3):
                self.set_joints(self.ik(X_WE, iterations=100))
            if any(self._touches(body) for body in avoid):
                worst_m = worst_rad = float("inf")
                break
            reached = self.X_WE()
            worst_m = max(worst_m, float(np.linalg.norm(reached[:3, 3] - X_WE[:3, 3])))
            worst_rad = max(worst_rad, float(rotation_distance(reached[:3, :3], X_WE[:3, :3])))
        self.set_joints(saved)
        return worst_m, worst_rad

    def reaches(self, X_WEs: np.ndarray, avoid: tuple[int, ...] = ()) -> bool:
        """Whether the arm follows gripper poses (N, 4, 4) in turn within REACH_M and REACH_RAD, clear of
        the bodies `avoid` (`path_reach_error`)."""
        miss_m, miss_rad = self.path_reach_error(X_WEs, avoid)
        return miss_m < REACH_M and miss_rad < REACH_RAD

    def _touches(self, body: int) -> bool:
        """Whether an arm link (the base and the hand aside) touches the body; one query for all links."""
        points = pb.getClosestPoints(self.body, body, 0.0, physicsClientId=self.client)
        return any(0 <= p[3] <= len(ARM) for p in points)

    def set_joints(self, joints: np.ndarray) -> None:
        """Put the arm at these joint angles at once (no physics)."""
        for j, value in zip(ARM, joints, strict=True):
            pb.resetJointState(self.body, j, float(value), physicsClientId=self.client)

    # --- control ---------------------------------------------------------------------------------

    def hold(self, joints: np.ndarray) -> None:
        """Drive the arm towards these joint angles, speed- and force-limited, and the fingers to theirs."""
        for j, value in zip(ARM, joints, strict=True):
            pb.setJointMotorControl2(
                self.body,
                j,
                pb.POSITION_CONTROL,
                targetPosition=float(value),
                force=self.limits.arm_force_n,
                maxVelocity=self.limits.joint_speed_rad_s,
                physicsClientId=self.client,
            )
        for j in FINGERS:
            pb.setJointMotorControl2(
                self.body,
                j,
                pb.POSITION_CONTROL,
                targetPosition=self.finger_target,
                force=self.limits.grip_force_n,
                maxVelocity=0.1,
                physicsClientId=self.client,
            )

    def move_to(
        self,
        X_WE: np.ndarray,
        step: Callable[[], None],
        dt: float,
        settle_s: float = 0.15,
        pressed: Callable[[], np.ndarray] | None = None,
    ) -> float:
        """Go to a gripper pose along the straight, slerped path at the speed limits; each control tick
        solves the IK of the next waypoint. `pressed()` (3,), the contact force (N, world) on what the hand
        holds, makes the path give way to it (`MotionLimits.yield_*`). Returns how far (m) the gripper
        ended from the goal, moved by what it gave way."""
        start = self.X_WE()
        distance = float(np.linalg.norm(X_WE[:3, 3] - start[:3, 3]))
        turn = float(rotation_distance(X_WE[:3, :3], start[:3, :3]))
        duration = max(distance / self.limits.speed_m_s, turn / self.limits.turn_rad_s, 2 * dt)
        ticks = int(np.ceil(duration / dt))
        given = np.zeros(3)  # how far the path has given way
        settle = int(settle_s / dt)
        for i in range(1, ticks + settle + 1):
            waypoint = interpolate(start, X_WE, i / ticks) if i <= ticks else X_WE.copy()
            if pressed is not None:
                given = self._give_way(given, pressed(), dt)
                waypoint[:3, 3] += given
            self.hold(self.ik(waypoint))
            step()
        return float(np.linalg.norm(self.X_WE()[:3, 3] - X_WE[:3, 3] - given))

    def _give_way(self, given: np.ndarray, force: np.ndarray, dt: float) -> np.ndarray:
        """The path's offset after a tick of yielding to `force`, within the speed and distance limits."""
        limits = self.limits
        velocity = _capped(limits.yield_m_s_per_n * force, limits.yield_speed_m_s)
        return _capped(given + velocity * dt, limits.yield_m)

    def grip(self, closed: bool, step: Callable[[], None], dt: float, seconds: float = 0.6) -> None:
        """Close the fingers (they stop where the object stops them) or open them fully."""
        self.finger_target = 0.0 if closed else FINGER_MAX_M
        joints = self.joints()
        for _ in range(int(seconds / dt)):
            self.hold(joints)
            step()


def _capped(vector: np.ndarray, length: float) -> np.ndarray:
    """The vector, scaled down to `length` where it is longer."""
    norm = float(np.linalg.norm(vector))
    return vector * (length / norm) if norm > length else vector
