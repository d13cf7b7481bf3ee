"""Procedural task objects: metric, watertight, vertex-coloured meshes.

Object frame of every mesh: origin at the centre of its base, +z up, so that an object resting
on a table has its frame on the table plane.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh

from spot_pipeline.synth.texture import printed_text, value_noise

SECTIONS = 72
MAX_EDGE = 0.01  # subdivide so that vertex colours can carry a pattern


Albedo = Callable[[np.ndarray], np.ndarray]  # object-frame points (N, 3) → RGB albedo (N, 3) in [0, 1]


@dataclass(frozen=True)
class Material:
    """How a surface reflects light beyond its albedo (Blinn-Phong), as the phone-realism renderer uses it."""

    specular: float = 0.0  # strength of the highlight: 0 matte (cork, cardboard) … ~0.8 polished metal
    shininess: float = 30.0  # Blinn-Phong exponent: ~10 satin plastic, ~60 glaze, ~150 polished metal


MATTE = Material()
GLAZE = Material(specular=0.5, shininess=60.0)
METAL = Material(specular=0.8, shininess=120.0)
PLASTIC = Material(specular=0.25, shininess=15.0)


@dataclass
class ObjectModel:
    """A synthetic object: its mesh and the named points tasks need (object frame, metres)."""

    name: str
    mesh: trimesh.Trimesh
    points: dict[str, np.ndarray] = field(default_factory=dict)
    dims: dict[str, float] = field(default_factory=dict)
    symmetric_about_z: bool = False  # the shape is a solid of revolution about its z axis
    # Albedo evaluated per pixel by the phone-realism renderer (the vertex colours sample it at 1 cm).
    albedo: Albedo | None = None
    material: Material = MATTE


def _cylinder(radius: float, z0: float, z1: float, sections: int = SECTIONS) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius, z1 - z0, sections=sections)
    m.apply_translation([0, 0, (z0 + z1) / 2])
    return m


def _frustum(r0: float, r1: float, z0: float, z1: float) -> trimesh.Trimesh:
    angles = np.linspace(0, 2 * np.pi, SECTIONS, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    verts = np.vstack([np.c_[ring * r0, np.full(SECTIONS, z0)], np.c_[ring * r1, np.full(SECTIONS, z1)]])
    return trimesh.convex.convex_hull(verts)


def _box(extents, center) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents)
    m.apply_translation(center)
    return m


def _finish(parts_union: trimesh.Trimesh, colour: Callable[[np.ndarray], np.ndarray]) -> trimesh.Trimesh:
    mesh = parts_union
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, MAX_EDGE)
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    rgb = np.clip(colour(mesh.vertices), 0, 1)
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh, vertex_colors=np.c_[(rgb * 255).astype(np.uint8), np.full(len(rgb), 255, np.uint8)]
    )
    assert mesh.is_watertight, "procedural mesh must be watertight"
    return mesh


def footprint_radius(mesh: trimesh.Trimesh) -> float:
    """How far the mesh reaches from its frame's z axis (m): the radius of its footprint."""
    return float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())


def finish_model(
    name: str,
    parts_union: trimesh.Trimesh,
    albedo: Albedo,
    material: Material = MATTE,
    symmetric_about_z: bool = False,
) -> ObjectModel:
    """An object model from a watertight mesh and its albedo: subdivided, vertex-coloured, measured."""
    mesh = _finish(parts_union, albedo)
    dims = {
        "height": float(mesh.bounds[1, 2]),
        "radius": footprint_radius(mesh),
    }
    return ObjectModel(
        name, mesh, dims=dims, symmetric_about_z=symmetric_about_z, albedo=albedo, material=material
    )


def _palette(base, accent, pattern: np.ndarray, grain: np.ndarray) -> np.ndarray:
    base, accent = np.asarray(base, float), np.asarray(accent, float)
    mix = pattern[:, None]
    return (base * (1 - mix) + accent * mix) * (0.85 + 0.3 * grain[:, None])


def mug() -> ObjectModel:
    """A mug with a handle on +x: outer radius 4 cm, height 9.5 cm."""
    r, h, wall = 0.040, 0.095, 0.0045
    body = _cylinder(r, 0, h).difference(_cylinder(r - wall, 0.007, h + 0.01))
    handle = trimesh.creation.torus(0.028, 0.006, major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([r, 0, h * 0.5])
    handle = handle.difference(_cylinder(r - wall / 2, -0.1, 0.2))
    body = body.union(handle)

    def colour(p):
        band = (np.abs(p[:, 2] - 0.05) < 0.012).astype(float)
        dots = (value_noise(p, 60.0, seed=11) > 0.68).astype(float)
        return _palette(
            [0.12, 0.32, 0.72], [0.95, 0.93, 0.88], np.maximum(band, dots), value_noise(p, 30.0, seed=12)
        )

    def albedo(p):
        # A printed line of text on the band, opposite the handle.
        around = np.arctan2(p[:, 1], p[:, 0])
        on_band = (np.abs(p[:, 2] - 0.05) < 0.008) & (np.abs(np.abs(around) - np.pi) < 1.2)
        text = printed_text(around * r, p[:, 2] - 0.042, seed=13) * on_band
        return np.where(text[:, None] > 0, [0.1, 0.15, 0.4], colour(p))

    return ObjectModel(
        "mug",
        _finish(body, colour),
        points={"handle": np.array([r + 0.028, 0, h * 0.5]), "rim_center": np.array([0, 0, h])},
        dims={"radius": r, "height": h, "inner_radius": r - wall},
        albedo=albedo,
        material=GLAZE,
    )


def coaster() -> ObjectModel:
    """A cork coaster: radius 5.5 cm, 6 mm thick."""
    r, h = 0.055, 0.006
    disc = _cylinder(r, 0, h)

    def colour(p):
        return _palette(
            [0.62, 0.45, 0.28],
            [0.35, 0.22, 0.12],
            value_noise(p, 150.0, seed=21),
            value_noise(p, 40.0, seed=22),
        )

    return ObjectModel(
        "coaster",
        _finish(disc, colour),
        points={"top": np.array([0, 0, h])},
        dims={"radius": r, "height": h},
        symmetric_about_z=True,
        albedo=colour,
    )


def plant() -> ObjectModel:
    """A potted plant: a cylindrical pot (r 3.8 cm, h 7 cm) with foliage above it."""
    r, h = 0.038, 0.07
    pot = _cylinder(r, 0, h)
    parts = [pot, _cylinder(0.006, h - 0.005, h + 0.05, sections=16)]
    rng = np.random.default_rng(5)
    for _ in range(7):
        leaf = trimesh.creation.icosphere(2, 1.0)
        leaf.apply_scale(rng.uniform([0.02, 0.012, 0.01], [0.035, 0.02, 0.016]))
        angle = rng.uniform(0, 2 * np.pi)
        leaf.apply_transform(trimesh.transformations.rotation_matrix(angle, [0, 0, 1]))
        leaf.apply_translation([0.025 * np.cos(angle), 0.025 * np.sin(angle), h + rng.uniform(0.03, 0.07)])
        parts.append(leaf)
    body = trimesh.boolean.union(parts)

    def colour(p):
        leaf = (p[:, 2] > h + 0.002).astype(float)
        terracotta = _palette(
            [0.72, 0.36, 0.2],
            [0.55, 0.25, 0.14],
            value_noise(p, 50.0, seed=31),
            value_noise(p, 25.0, seed=32),
        )
        green = _palette(
            [0.15, 0.5, 0.15], [0.35, 0.65, 0.2], value_noise(p, 80.0, seed=33), value_noise(p, 25.0, seed=34)
        )
        return terracotta * (1 - leaf[:, None]) + green * leaf[:, None]

    return ObjectModel(
        "plant",
        _finish(body, colour),
        points={"base": np.zeros(3)},
        dims={"radius": r, "pot_height": h},
        albedo=colour,
        material=Material(specular=0.1, shininess=10.0),
    )


def vase(clearance: float = 0.004) -> ObjectModel:
    """A vase whose opening admits the plant's pot with `clearance` all round."""
    inner, outer, h, floor = 0.038 + clearance, 0.058, 0.17, 0.07
    body = _frustum(0.05, outer, 0, h * 0.6).union(_frustum(outer, 0.05, h * 0.6 - 1e-4, h))
    body = body.difference(_cylinder(inner, floor, h + 0.01))

    def colour(p):
        waves = 0.5 + 0.5 * np.sin(40 * p[:, 2] + 6 * np.arctan2(p[:, 1], p[:, 0]))
        return _palette(
            [0.85, 0.85, 0.78], [0.2, 0.45, 0.5], (waves > 0.7).astype(float), value_noise(p, 40.0, seed=41)
        )

    return ObjectModel(
        "vase",
        _finish(body, colour),
        points={"opening": np.array([0, 0, h]), "floor": np.array([0, 0, floor])},
        dims={"inner_radius": inner, "height": h, "floor": floor, "clearance": clearance},
        symmetric_about_z=True,
        albedo=colour,
        material=GLAZE,
    )


def kettle() -> ObjectModel:
    """A kettle with its spout towards +x and handle towards −x."""
    r, h = 0.075, 0.14
    body = _frustum(r, r * 0.8, 0, h).union(_cylinder(0.012, h - 0.002, h + 0.015, sections=24))
    spout = trimesh.creation.cylinder(0.011, 0.1, sections=24)
    spout.apply_transform(trimesh.transformations.rotation_matrix(np.radians(50), [0, 1, 0]))
    spout.apply_translation([r + 0.025, 0, 0.07])
    spout = spout.difference(_box([0.4, 0.4, 0.2], [0, 0, -0.1]))  # keep it above the base
    handle = trimesh.creation.torus(0.05, 0.009, major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([-r * 0.9, 0, 0.09])
    handle = handle.difference(_cylinder(r * 0.85, -0.1, 0.3))
    body = trimesh.boolean.union([body, spout, handle])
    tip = np.array([r + 0.025 + 0.05 * np.sin(np.radians(50)), 0, 0.07 + 0.05 * np.cos(np.radians(50))])

    def colour(p):
        stripes = (np.sin(80 * p[:, 2]) > 0.85).astype(float)
        return _palette([0.75, 0.12, 0.1], [0.95, 0.95, 0.95], stripes, value_noise(p, 30.0, seed=51))

    def albedo(p):
        # A maker's plate of small print on the body's side, away from the handle.
        around = np.arctan2(p[:, 1], p[:, 0])
        on_plate = (np.abs(p[:, 2] - 0.035) < 0.012) & (np.abs(around - 0.5 * np.pi) < 0.5)
        text = printed_text(around * r, p[:, 2] - 0.023, seed=53) * on_plate
        return np.where(text[:, None] > 0, [0.95, 0.9, 0.75], colour(p))

    return ObjectModel(
        "kettle",
        _finish(body, colour),
        points={"spout_tip": tip, "handle": np.array([-r * 0.9 - 0.05, 0, 0.09])},
        dims={"radius": r, "height": h},
        albedo=albedo,
        material=GLAZE,
    )


def plate() -> ObjectModel:
    """A plate of radius 11 cm with a raised rim, 1.6 cm tall."""
    r = 0.11
    body = _frustum(0.07, r, 0, 0.016).difference(_frustum(0.065, r - 0.012, 0.005, 0.0165))

    def colour(p):
        ring = (np.abs(np.linalg.norm(p[:, :2], axis=1) - 0.09) < 0.006).astype(float)
        return _palette([0.93, 0.92, 0.88], [0.15, 0.3, 0.6], ring, value_noise(p, 50.0, seed=61))

    return ObjectModel(
        "plate",
        _finish(body, colour),
        points={"rim": np.array([-r, 0, 0.014])},
        dims={"radius": r, "height": 0.016},
        symmetric_about_z=True,
        albedo=colour,
        material=GLAZE,
    )


def oven() -> ObjectModel:
    """An oven-like box (40 × 36 × 30 cm) with a narrow slot opening towards +x."""
    depth, width, height = 0.36, 0.40, 0.30
    slot_z, slot_h, slot_w = 0.12, 0.032, 0.28
    body = _box([depth, width, height], [0, 0, height / 2])
    slot = _box([depth - 0.03 + 0.02, slot_w, slot_h], [0.015 + 0.01, 0, slot_z + slot_h / 2])
    body = body.difference(slot)

    def colour(p):
        panel = (p[:, 2] > 0.22).astype(float)
        return _palette([0.55, 0.56, 0.58], [0.12, 0.12, 0.14], panel, value_noise(p, 60.0, seed=71))

    return ObjectModel(
        "oven",
        _finish(body, colour),
        points={
            "slot_mouth": np.array([depth / 2, 0, slot_z]),
            "slot_back": np.array([-depth / 2 + 0.03, 0, slot_z]),
        },
        dims={
            "slot_z": slot_z,
            "slot_height": slot_h,
            "slot_width": slot_w,
            "depth": depth,
            "height": height,
        },
        albedo=colour,
        material=Material(specular=0.45, shininess=40.0),  # brushed steel
    )


OBJECTS: dict[str, Callable[[], ObjectModel]] = {
    "mug": mug,
    "coaster": coaster,
    "plant": plant,
    "vase": vase,
    "kettle": kettle,
    "plate": plate,
    "oven": oven,
}


def hand_mesh() -> trimesh.Trimesh:
    """A skin-coloured hand-like occluder: a palm and four fingers, fingers along +x."""
    palm = trimesh.creation.icosphere(1, 1.0)
    palm.apply_scale([0.045, 0.04, 0.015])
    parts = [palm]
    for i, y in enumerate(np.linspace(-0.027, 0.027, 4)):
        finger = trimesh.creation.capsule(0.06 - 0.006 * abs(i - 1.5), 0.008, count=[8, 8])
        finger.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
        finger.apply_translation([0.055, y, 0.0])
        parts.append(finger)
    thumb = trimesh.creation.capsule(0.045, 0.009, count=[8, 8])
    thumb.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 3, [1, 0, 0]))
    thumb.apply_translation([0.02, -0.045, 0.01])
    parts.append(thumb)
    mesh = trimesh.util.concatenate(parts)
    skin = np.array([0.87, 0.66, 0.52]) * (0.9 + 0.2 * value_noise(mesh.vertices, 40.0, seed=81))[:, None]
    mesh.visual = trimesh.visual.ColorVisuals(
        mesh,
        vertex_colors=np.c_[(np.clip(skin, 0, 1) * 255).astype(np.uint8), np.full(len(skin), 255, np.uint8)],
    )
    return mesh
