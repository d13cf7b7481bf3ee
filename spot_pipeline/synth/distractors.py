"""Objects on the table that the task does not use: boxes, cans, bottles, books, placed out of its way."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.camera import project
from spot_pipeline.geometry import invert, make_pose, transform_points
from spot_pipeline.synth.meshes import (
    GLAZE,
    MATTE,
    METAL,
    PLASTIC,
    ObjectModel,
    finish_model,
    footprint_radius,
)
from spot_pipeline.synth.texture import printed_text, value_noise

CLEARANCE_M = 0.04  # between a distractor and anything the task moves


def _box_model(name: str, extents, base, accent, seed: int) -> ObjectModel:
    box = trimesh.creation.box(extents)
    box.apply_translation([0, 0, extents[2] / 2])

    def albedo(p):
        text = printed_text(p[:, 0] + p[:, 1], p[:, 2], seed=seed)
        blotch = (value_noise(p, 25.0, seed=seed) > 0.62).astype(float)
        colour = np.where(blotch[:, None] > 0, accent, base)
        return np.where(text[:, None] > 0, [0.08, 0.08, 0.1], colour)

    return finish_model(name, box, albedo, MATTE)


def _cylinder_model(name: str, radius: float, height: float, colours, material, seed: int) -> ObjectModel:
    body = trimesh.creation.cylinder(radius, height, sections=48)
    body.apply_translation([0, 0, height / 2])
    base, accent = np.asarray(colours[0]), np.asarray(colours[1])

    def albedo(p):
        around = np.arctan2(p[:, 1], p[:, 0]) * radius
        label = (p[:, 2] > 0.2 * height) & (p[:, 2] < 0.8 * height)
        text = printed_text(around, p[:, 2], seed=seed) * label
        colour = np.where(label[:, None], accent, base)
        return np.where(text[:, None] > 0, [0.9, 0.9, 0.85], colour)

    return finish_model(name, body, albedo, material, symmetric_about_z=True)


def _bottle_model(seed: int) -> ObjectModel:
    angles = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    profile = [(0.036, 0.0), (0.036, 0.14), (0.014, 0.19), (0.014, 0.22)]
    parts = []
    for (r0, z0), (r1, z1) in itertools.pairwise(profile):
        verts = np.vstack(
            [np.c_[ring * r0, np.full(len(ring), z0)], np.c_[ring * r1, np.full(len(ring), z1)]]
        )
        parts.append(trimesh.convex.convex_hull(verts))
    bottle = trimesh.boolean.union(parts)

    def albedo(p):
        label = (p[:, 2] > 0.04) & (p[:, 2] < 0.11)
        text = printed_text(np.arctan2(p[:, 1], p[:, 0]) * 0.036, p[:, 2], seed=seed) * label
        colour = np.where(label[:, None], [0.85, 0.2, 0.15], [0.2, 0.5, 0.3])
        return np.where(text[:, None] > 0, [0.95, 0.95, 0.9], colour)

    return finish_model("bottle", bottle, albedo, PLASTIC, symmetric_about_z=True)


DISTRACTORS: dict[str, Callable[[], ObjectModel]] = {
    "cereal_box": lambda: _box_model("cereal_box", [0.14, 0.05, 0.2], [0.9, 0.7, 0.1], [0.7, 0.15, 0.1], 91),
    "book": lambda: _box_model("book", [0.22, 0.15, 0.03], [0.2, 0.3, 0.55], [0.8, 0.8, 0.75], 92),
    "tea_box": lambda: _box_model("tea_box", [0.08, 0.08, 0.12], [0.3, 0.6, 0.35], [0.95, 0.9, 0.8], 93),
    "soda_can": lambda: _cylinder_model(
        "soda_can", 0.033, 0.122, ([0.75, 0.75, 0.78], [0.75, 0.1, 0.1]), METAL, 94
    ),
    "jar": lambda: _cylinder_model("jar", 0.045, 0.1, ([0.95, 0.95, 0.92], [0.25, 0.2, 0.5]), GLAZE, 95),
    "bottle": lambda: _bottle_model(96),
}


def place_distractors(
    rng: np.random.Generator,
    count: int,
    X_WTab: np.ndarray,
    keep_out_Tab: list[tuple[np.ndarray, float]],
    X_WC0: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
) -> list[tuple[ObjectModel, np.ndarray]]:
    """Up to `count` distractors (model, X_WO) on the table, clear of the task and in the first view.

    `keep_out_Tab`: (xy centre in the table frame, radius) of everything the task occupies or sweeps.
    A distractor may sit behind the task objects but not hide them: it stays off the line of sight
    from the first camera to each kept-out centre.
    """
    names = list(DISTRACTORS)
    chosen = [DISTRACTORS[n]() for n in rng.choice(names, size=min(count, len(names)), replace=False)]
    centre = np.mean([c for c, _ in keep_out_Tab], axis=0)
    eye_Tab = transform_points(invert(X_WTab), X_WC0[:3, 3][None])[0]
    X_CTab = invert(X_WC0) @ X_WTab
    placed: list[tuple[ObjectModel, np.ndarray]] = []
    occupied = list(keep_out_Tab)
    for model in chosen:
        radius = footprint_radius(model.mesh)
        for _ in range(300):
            xy = centre + rng.uniform(0.12, 0.4) * np.array(
                [np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)]
            )
            if any(np.linalg.norm(xy - c) < r + radius + CLEARANCE_M for c, r in occupied):
                continue
            if _blocks_view(xy, radius, eye_Tab[:2], keep_out_Tab):
                continue
            uv, z = project(K, transform_points(X_CTab, np.array([[*xy, 0.0]])))
            w, h = size
            if z[0] <= 0 or not (0.1 * w < uv[0, 0] < 0.9 * w and 0.1 * h < uv[0, 1] < 0.9 * h):
                continue
            yaw = Rotation.from_rotvec([0, 0, rng.uniform(-np.pi, np.pi)]).as_matrix()
            placed.append((model, X_WTab @ make_pose(yaw, [*xy, 0.0])))
            occupied.append((xy, radius))
            break
    return placed


def _blocks_view(xy: np.ndarray, radius: float, eye_xy: np.ndarray, keep_out: list) -> bool:
    """Whether a footprint lies between the camera and a kept-out centre (seen from above)."""
    for c, r in keep_out:
        direction = c - eye_xy
        length = np.linalg.norm(direction)
        s = np.clip((xy - eye_xy) @ direction / max(length**2, 1e-9), 0, 1)
        if s < 1 and np.linalg.norm(eye_xy + s * direction - xy) < radius + r:
            return True
    return False
