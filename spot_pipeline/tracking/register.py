"""Registration from a mask: icosphere × in-plane hypotheses, render-and-compare, refine the best few."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.render import crop_intrinsics, square_box
from spot_pipeline.tracking.model import Observation, TrackedObject
from spot_pipeline.tracking.refine import RefineConfig, refine
from spot_pipeline.tracking.score import Comparison, inside_crop, sample_crop, score_poses
from spot_pipeline.tracking.spin import best_spin


@dataclass
class RegisterConfig:
    """Hypothesis grid and how many of the best are refined."""

    subdivisions: int = 1  # icosphere: 1 → 42 viewpoints, 2 → 162
    in_plane: int = 12
    cells: int = 40  # render resolution of the hypothesis scoring
    refine_best: int = 6
    distinct_m: float = 0.004  # two hypotheses whose renders differ by less than this are one
    polish_deg: tuple[float, ...] = (12.0, 6.0)  # the best are turned by these about each camera axis
    flip_margin: float = 0.005  # a half-turned winner must score this much better to replace it
    refine: RefineConfig = field(
        default_factory=lambda: RefineConfig(renders=3, iterations=5, window_px=(6, 4, 3, 2, 2, 1))
    )
    final: RefineConfig = field(
        default_factory=lambda: RefineConfig(renders=3, iterations=6, window_px=(2, 1), cells=48)
    )


@dataclass
class Registration:
    """The registered pose with its scores."""

    X_CO: np.ndarray
    score: float
    depth_fit: float
    silhouette: float
    hypotheses: int


@functools.cache
def viewpoint_rotations(subdivisions: int, in_plane: int) -> np.ndarray:
    """Rotations R_CO (N, 3, 3) looking at the object from every icosphere vertex, each at in-plane turns."""
    views = trimesh.creation.icosphere(subdivisions).vertices  # directions object → camera
    out = []
    for v in views:
        z = -v / np.linalg.norm(v)  # camera looks at the object
        helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        R_OC = np.stack([x, np.cross(z, x), z], axis=1)
        for angle in np.arange(in_plane) * 2 * np.pi / in_plane:
            spin = Rotation.from_rotvec([0, 0, angle]).as_matrix()
            out.append((R_OC @ spin).T)
    out = np.array(out)
    out.setflags(write=False)  # cached and shared
    return out


def standing_rotations(R_CW: np.ndarray, up_O: np.ndarray, up_W: np.ndarray, turns: int) -> np.ndarray:
    """Rotations R_CO (turns, 3, 3) of an object standing with its up_O along the world's up_W, at
    evenly spaced turns about that axis: where gravity and the object's resting side are known, the
    hypotheses a coarse sphere grid samples 25° apart, every few degrees."""
    R_WO_up, _ = Rotation.align_vectors([up_W], [up_O])
    spins = Rotation.from_rotvec(np.outer(np.arange(turns) * 2 * np.pi / turns, up_W / np.linalg.norm(up_W)))
    out = R_CW @ (spins * R_WO_up).as_matrix()
    out.setflags(write=False)
    return out


def _place(obj: TrackedObject, R_CO: np.ndarray, centre_C: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) with the object's box centre at centre_C."""
    X = np.tile(np.eye(4), (len(R_CO), 1, 1))
    X[:, :3, :3] = R_CO
    X[:, :3, 3] = centre_C - R_CO @ obj.centre_O
    return X


def _recentre(obs: Observation, obj: TrackedObject, X: np.ndarray, box, cells: int) -> np.ndarray:
    """Shift each pose so its render has the mask's centroid and median depth (translation fix-up)."""
    K_crop = crop_intrinsics(obs.K, box, (cells, cells))
    depth_o = sample_crop(obs.depth, box, cells)
    mask_o = sample_crop(obs.mask, box, cells).astype(bool) & (depth_o > 0)
    v, u = np.nonzero(mask_o)
    target_uv, target_z = np.array([u.mean(), v.mean()]), float(np.median(depth_o[mask_o]))
    # Only what falls inside the image is compared with the mask (an object may cross the border).
    depth_r = obj.renderer.render(K_crop, X, (cells, cells)).depth * inside_crop(obs, box, cells)[None]
    out = X.copy()
    for i, d in enumerate(depth_r):
        vv, uu = np.nonzero(d > 0)
        if len(uu) == 0:
            continue
        shift_uv = target_uv - np.array([uu.mean(), vv.mean()])
        centre_C = X[i, :3, :3] @ obj.centre_O + X[i, :3, 3]
        z = centre_C[2] + target_z - float(np.median(d[d > 0]))
        uv = centre_C[:2] / centre_C[2] * np.diag(K_crop)[:2] + K_crop[:2, 2] + shift_uv
        new_centre = np.array(
            [(uv[0] - K_crop[0, 2]) / K_crop[0, 0] * z, (uv[1] - K_crop[1, 2]) / K_crop[1, 1] * z, z]
        )
        out[i, :3, 3] += new_centre - centre_C
    return out


def _distinct(
    obj: TrackedObject, obs: Observation, X: np.ndarray, order: np.ndarray, box, count: int, tol: float
):
    """The first `count` poses in `order` whose renders differ from every pose already kept."""
    K_crop = crop_intrinsics(obs.K, box, (24, 24))
    candidates = order[: count * 8]
    depth = obj.renderer.render(K_crop, X[candidates], (24, 24)).depth
    kept: list[int] = []
    for i, d in enumerate(depth):
        same = False
        for j in kept:
            union = (d > 0) | (depth[j] > 0)
            if np.mean(np.abs(d - depth[j])[union]) < tol:
                same = True
                break
        if not same:
            kept.append(i)
        if len(kept) == count:
            break
    return candidates[kept]


def _polish(
    obs: Observation, obj: TrackedObject, X: np.ndarray, box, cells: int, steps_deg: tuple[float, ...]
) -> np.ndarray:
    """Each pose (N, 4, 4) replaced by the best-scoring of itself and its turns by ±step about the
    camera axes through the object's centre, step by step."""
    for step in steps_deg:
        turns = [np.eye(3)] + [
            Rotation.from_rotvec(axis * sign * np.radians(step)).as_matrix()
            for axis in np.eye(3)
            for sign in (-1.0, 1.0)
        ]
        centre_C = X[:, :3, :3] @ obj.centre_O + X[:, :3, 3]  # (N, 3)
        candidates = np.tile(X[:, None], (1, len(turns), 1, 1))  # (N, T, 4, 4)
        for k, turn in enumerate(turns):
            candidates[:, k, :3, :3] = turn @ X[:, :3, :3]
            candidates[:, k, :3, 3] = centre_C - candidates[:, k, :3, :3] @ obj.centre_O
        flat = _recentre(obs, obj, candidates.reshape(-1, 4, 4), box, cells)
        value = score_poses(obs, obj, flat, box, cells).value.reshape(len(X), len(turns))
        X = flat.reshape(len(X), len(turns), 4, 4)[np.arange(len(X)), np.argmax(value, axis=1)]
    return X


def _masked(obs: Observation) -> Observation:
    """The observation restricted to the (slightly grown) mask, so refinement cannot slide off the object."""
    grown = cv2.dilate(obs.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    masked = Observation(np.where(grown, obs.depth, 0.0).astype(np.float32), obs.K, obs.rgb, obs.mask)
    return masked


def _best_flip(
    obs: Observation, masked: Observation, obj: TrackedObject, X_CO: np.ndarray, box, config: RegisterConfig
) -> np.ndarray:
    """X_CO or one of its half turns about the object's principal axes, refined, whichever explains the
    view best: a box with a slot on one face fits nearly as well turned round, and only the fine
    comparison sees the slot."""
    flipped = [refine(masked, obj, X_CO @ flip, config.final).X_CO for flip in obj.flips_O]
    candidates = np.stack([X_CO, *flipped])
    value = score_poses(obs, obj, candidates, box, 64).value
    best = int(np.argmax(value))
    return candidates[best] if value[best] > value[0] + config.flip_margin else X_CO


def register(
    obs: Observation,
    obj: TrackedObject,
    config: RegisterConfig | None = None,
    extra: list[np.ndarray] | None = None,
    rotations: np.ndarray | None = None,
    centre_C: np.ndarray | None = None,
) -> Registration | None:
    """The object's pose in a frame whose `obs.mask` outlines it; None when the mask has no depth."""
    config = config or RegisterConfig()
    if obs.mask is None or not (obs.mask & obs.valid).any():
        return None
    v, u = np.nonzero(obs.mask)
    mask_box = (u.min() - 0.5, v.min() - 0.5, u.max() + 0.5, v.max() + 0.5)
    box = square_box(mask_box, 1.3)
    if centre_C is None:
        z = float(np.median(obs.depth[obs.mask & obs.valid]))
        cu, cv = (mask_box[0] + mask_box[2]) / 2, (mask_box[1] + mask_box[3]) / 2
        centre_C = np.array([(cu - obs.K[0, 2]) / obs.K[0, 0] * z, (cv - obs.K[1, 2]) / obs.K[1, 1] * z, z])
    R = viewpoint_rotations(config.subdivisions, config.in_plane) if rotations is None else rotations
    X = _place(obj, R, centre_C)
    X = _recentre(obs, obj, X, box, config.cells)
    if extra:
        X = np.concatenate([X, np.asarray(extra).reshape(-1, 4, 4)])
    scores = score_poses(obs, obj, X, box, config.cells)
    best = _distinct(obj, obs, X, np.argsort(-scores.value), box, config.refine_best, config.distinct_m)
    # The grid is coarse (up to ~25° from any pose) and refinement converges from ~10°: a local search
    # around each of the best first brings them into its reach.
    hypotheses = len(X)
    X, best = _polish(obs, obj, X[best], box, config.cells, config.polish_deg), np.arange(len(best))
    masked = _masked(obs)
    refined = np.array([refine(masked, obj, X[i], config.refine).X_CO for i in best])
    rescored = score_poses(obs, obj, refined, box, 64)
    winner = int(np.argmax(rescored.value))
    X_final = refine(masked, obj, refined[winner], config.final).X_CO
    # The mask may come from a detector that guessed the turn of a near-symmetric object; the depth
    # and colours around it have the last word.
    if not obj.symmetric_z:
        turned = best_spin(Observation(obs.depth, obs.K, obs.rgb), obj, X_final, obj.spin_axis).X_CO
        if turned is not None:
            X_final = refine(masked, obj, turned, config.final).X_CO
    X_final = _best_flip(obs, masked, obj, X_final, box, config)
    final: Comparison = score_poses(obs, obj, X_final[None], box, 64)
    return Registration(
        X_final, float(final.value[0]), float(final.depth_fit[0]), float(final.silhouette[0]), hypotheses
    )
