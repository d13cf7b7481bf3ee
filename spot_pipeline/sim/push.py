"""Pushing the rest of the way. Where the hand holding a source cannot follow it to the end (a plate's rim
into an oven's slot: the fingers above and below the rim stand taller than the slot), the gripper lets
go and pushes the source along what is left of the motion with its closed fingertips, as a person
slides a plate home with a finger. Only a motion that is left level and without a turn is pushed."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import make_pose, rotation_distance
from spot_pipeline.sim.grasp import FINGER_Z
from spot_pipeline.sim.robot import Panda

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class PushConfig:
    """When a motion is a push, and how the fingertips come at it."""

    max_rise_m: float = 0.015  # what is left rises or sinks less than this (the source let go falls) …
    max_turn_deg: float = 10.0  # … and turns less than this
    max_slope: float = 0.25  # … and rises or sinks less than this share of its level distance
    min_distance_m: float = 0.005  # shorter than this, nothing is left to push
    support_radius_m: float = 0.005  # the target within this under the source's centre holds it up …
    support_margin_m: float = 0.01  # … where it also does this far behind the centre
    edge_m: float = 0.01  # the source's back edge: its points this close to the rearmost one
    back_off_m: float = 0.03  # the fingertips start this far behind the edge
    clear_m: float = 0.06  # and come down to it from this high
    pushes: int = 3  # at most this many, each to the policy's newest prediction
    pitches_deg: tuple[float, ...] = (0.0, 20.0, 40.0, 60.0)  # the fingers tipped down, tried in turn …
    rolls_deg: tuple[float, ...] = (0.0, 90.0)  # … and turned about their axis, for the first the arm reaches


def planar_rest(X_WS: np.ndarray, X_WS_goal: np.ndarray, config: PushConfig) -> np.ndarray | None:
    """(3,) the level displacement left from X_WS to X_WS_goal, where what is left is a push: nearly level
    and nearly without a turn, and not too short; else None."""
    shift = X_WS_goal[:3, 3] - X_WS[:3, 3]
    rise = float(shift @ UP)
    level = shift - rise * UP
    turn = float(np.degrees(rotation_distance(X_WS_goal[:3, :3], X_WS[:3, :3])))
    distance = float(np.linalg.norm(level))
    if abs(rise) > min(config.max_rise_m, config.max_slope * distance) or turn > config.max_turn_deg:
        return None
    return level if distance >= config.min_distance_m else None


def supported(
    vertices_T: np.ndarray,
    centre_T: np.ndarray,
    along_T: np.ndarray,
    target_points: np.ndarray,
    up_T: np.ndarray,
    config: PushConfig,
) -> bool:
    """Whether the target holds up a source let go where it is (vertices_T (N, 3) and its centre of mass,
    in the target frame), before a push along along_T (3,): target surface, at most `max_rise_m` below
    the source's bottom, under the centre and `support_margin_m` behind it. A plate let go with its
    centre over the oven's sill tips off it."""
    heights = target_points @ up_T
    bottom = float((vertices_T @ up_T).min())
    level = (heights <= bottom + 0.005) & (heights >= bottom - config.max_rise_m)
    for point in (centre_T, centre_T - along_T / np.linalg.norm(along_T) * config.support_margin_m):
        lateral = target_points - point - np.outer(heights - point @ up_T, up_T)
        if not np.any(level & (np.linalg.norm(lateral, axis=1) <= config.support_radius_m)):
            return False
    return True


def push_poses(
    vertices_W: np.ndarray,
    shift_W: np.ndarray,
    config: PushConfig,
    pitch_rad: float = 0.0,
    roll_rad: float = 0.0,
) -> tuple[np.ndarray, ...]:
    """Gripper poses X_WE (above the start, the start, the end) that push a source whose vertices are
    vertices_W (N, 3) by the level shift_W (3,): the closed fingers point along the push, tipped down
    by pitch_rad and turned about their own axis by roll_rad (0: side by side across the push), their
    tips on the middle of the source's back edge."""
    distance = float(np.linalg.norm(shift_W))
    along = shift_W / distance
    across = np.cross(UP, along)
    pointing = np.cos(pitch_rad) * along - np.sin(pitch_rad) * UP
    R_WE = np.stack([np.cross(across, pointing), across, pointing], axis=1)
    R_WE = R_WE @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()
    behind = vertices_W @ along
    edge = vertices_W[behind <= behind.min() + config.edge_m]
    contact = edge.mean(axis=0) + along * (behind.min() - edge.mean(axis=0) @ along)
    E = contact - pointing * FINGER_Z[1]  # the fingertips lie this far past E
    start = E - along * config.back_off_m
    end = E + along * distance
    return make_pose(R_WE, start + UP * config.clear_m), make_pose(R_WE, start), make_pose(R_WE, end)


def push_turn(
    robot: Panda, target: int, vertices_W: np.ndarray, shift: np.ndarray, config: PushConfig
) -> tuple[float, float] | None:
    """(pitch, roll) radians: the first way of holding the fingers for the push of the source at
    vertices_W (N, 3) that the arm reaches all along, without touching the target body; None where there
    is none."""
    for pitch, roll in itertools.product(np.radians(config.pitches_deg), np.radians(config.rolls_deg)):
        poses = push_poses(vertices_W, shift, config, pitch, roll)
        if robot.reaches(np.stack(poses), avoid=(target,)):
            return float(pitch), float(roll)
    return None
