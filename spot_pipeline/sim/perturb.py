"""Perturbations an episode meets on purpose: the held object slipping in the fingers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import interpolate, invert, make_pose
from spot_pipeline.sim.bodies import inertial_pose
from spot_pipeline.sim.scene import Scene

LOOSE_GRIP_N = 4.0  # the hold while the object slips
SLIP_S = 0.3  # the slip's duration
REGRIP_S = 0.15  # the object is held where it slipped to while the fingers close on it again


def slip(scene: Scene, step: Callable[[], None], slip_deg: float, slip_m: float) -> tuple[float, float]:
    """Slip the held object in the loosened fingers: it turns slip_deg about their closing axis and sags
    slip_m between the pads (along gravity, in their plane), then the grip tightens again. The object is
    driven along the slip at the velocity that keeps it on course, whatever its weight: a push through
    the friction of a 4 N grip made a heavy kettle fall out of the fingers. Returns the slip reached
    in the hand (degrees, metres)."""
    robot, client = scene.robot, scene.client
    X_WE0 = robot.X_WE()
    closing = X_WE0[:3, 1]
    sag_W = np.array([0.0, 0.0, -1.0]) + closing * closing[2]
    sag_W /= max(np.linalg.norm(sag_W), 1e-9)
    turn = make_pose(Rotation.from_rotvec([0.0, np.radians(slip_deg), 0.0]).as_matrix())
    X_ES0 = invert(X_WE0) @ scene.X_WS()
    X_ES1 = make_pose(t=X_WE0[:3, :3].T @ sag_W * slip_m) @ turn @ X_ES0
    X_SI = inertial_pose(client, scene.source)
    grip = robot.limits.grip_force_n
    robot.limits.grip_force_n = LOOSE_GRIP_N
    joints = robot.joints()
    ticks, hold = max(int(SLIP_S / scene.dt), 1), int(REGRIP_S / scene.dt)
    for i in range(1, ticks + hold + 1):
        if i == ticks + 1:
            robot.limits.grip_force_n = grip
        X_WI_goal = robot.X_WE() @ interpolate(X_ES0, X_ES1, min(i / ticks, 1.0)) @ X_SI
        X_WI = scene.X_WS() @ X_SI
        linear = (X_WI_goal[:3, 3] - X_WI[:3, 3]) / scene.dt
        angular = Rotation.from_matrix(X_WI_goal[:3, :3] @ X_WI[:3, :3].T).as_rotvec() / scene.dt
        pb.resetBaseVelocity(scene.source, linear.tolist(), angular.tolist(), physicsClientId=client)
        robot.hold(joints)
        step()
    X_ES = invert(robot.X_WE()) @ scene.X_WS()
    turned = Rotation.from_matrix(X_ES[:3, :3] @ X_ES0[:3, :3].T).as_rotvec()[1]  # about E's y
    # How far the object moved between the pads: the point of it that lay midway between them.
    held_S = invert(X_ES0)[:3, 3]
    moved_E = X_ES[:3, :3] @ held_S + X_ES[:3, 3]
    return float(np.degrees(turned)), float(moved_E @ (X_WE0[:3, :3].T @ sag_W))
