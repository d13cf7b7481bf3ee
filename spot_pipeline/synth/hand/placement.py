"""Where the palm goes: every roll at a few positions, climbed from the best, scored by the grasp.

How the palm is turned about x (its normal) and where exactly it sits are not given by the tasks, so
placements are searched for the one whose digits wrap the object best without entering it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from spot_pipeline.synth.hand.skeleton import (
    INNER,
    NONE,
    OUTER,
    STUCK,
    Distance,
    HandShape,
    close_digits,
    palm_axes,
    phalanx_clearances,
    superellipsoid,
    unit_sphere,
)
from spot_pipeline.synth.hand.surface import Surface

PALM_CLEARANCE = 0.005  # the palm stops this far short of the object
MAX_BACK_OFF = 0.08  # the palm moves back along −x at most this far to clear the object
TOUCH = 0.0015  # a phalanx whose surface is within this of the object's touches it
TIP_NEAR = 0.01  # a fingertip this close to the object's surface rests on it
FINALISTS = 3  # placements closed again, finely, on the mesh itself
ROLLS_DEG = (0.0, 90.0, 180.0, 270.0)  # palm normal +z, −y, −z, +y in H
# Where the palm sits beyond its roll: moved along −normal away from the object (offset), farther
# back than just clears it so that the fingers have room to bend (extra), and sideways (shift).
START_OFFSETS, START_EXTRAS, START_SHIFTS = (0.0, 0.016, 0.032), (0.0, 0.02), (-0.01, 0.0, 0.01)
STEPS = {"offset": 0.008, "extra": 0.01, "shift": 0.01}
LIMITS = {"offset": (0.0, 0.04), "extra": (0.0, 0.03), "shift": (-0.03, 0.03)}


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


def back_off(distance: Distance, axes: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How far (C,) to move palms (axes (C, 3, 3), centres (C, 3)) along −x to clear the object; the gaps."""
    points = centres[:, None] + superellipsoid(unit_sphere(2).vertices) @ axes.transpose(0, 2, 1)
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
