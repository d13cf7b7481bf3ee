"""The hand's mesh: palm, phalanges and a sleeved forearm clear of the object, coloured."""

from __future__ import annotations

import numpy as np
import trimesh

from spot_pipeline.synth.hand.placement import PALM_CLEARANCE, Placement
from spot_pipeline.synth.hand.skeleton import PALM_HALF, Distance, HandShape, superellipsoid, unit_sphere
from spot_pipeline.synth.texture import value_noise

FOREARM_LENGTH = 0.28
WRIST_SEMI, ELBOW_SEMI = (0.03, 0.02), (0.04, 0.034)  # forearm semi-axes: across the palm, along its normal
SLEEVE_END_SEMI = (0.047, 0.041)
FOREARM_TILTS_DEG = (20.0, 30.0, 40.0, 55.0, 70.0)  # up from −x; the first that clears the object
FOREARM_YAWS_DEG = (0.0, 20.0, -20.0, 40.0, -40.0)
SKIN_RGB = np.array([0.87, 0.66, 0.52])
SLEEVE_RGB = np.array(
    [[0.16, 0.2, 0.32], [0.3, 0.3, 0.32], [0.42, 0.12, 0.12], [0.18, 0.3, 0.2], [0.7, 0.68, 0.62]]
)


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
    sphere = unit_sphere(3)
    # The palm axes (forward, thumbward, normal) are left-handed: turn the faces to face outwards.
    faces = sphere.faces[:, ::-1] if np.linalg.det(axes) < 0 else sphere.faces.copy()
    return trimesh.Trimesh(centre + superellipsoid(sphere.vertices) @ axes.T, faces, process=False)


def _rgba(rgb: np.ndarray) -> np.ndarray:
    return np.c_[(np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), np.full(len(rgb), 255, np.uint8)]


def assemble(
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
