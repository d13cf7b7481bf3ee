"""The hand's skeleton: its digits, the palm's axes and shape, and each digit closing on the object.

Each digit closes the way a hand closes on a handle: joint by joint from the knuckle out, every
joint bends in the digit's plane (through its base, spanned by +x and the palm's normal) until its
phalanx touches the object's surface; the thumb bends the other way, opposing.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

PALM_HALF = np.array([0.045, 0.04, 0.0125])  # half length (along the fingers), half width, half thickness
THUMB_TILT_DEG = 30.0  # the thumb closes across the palm as well as towards it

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
def unit_sphere(subdivisions: int) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions, 1.0)


def superellipsoid(unit: np.ndarray) -> np.ndarray:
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
