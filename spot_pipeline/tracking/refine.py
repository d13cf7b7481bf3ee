"""Render → projective correspondences → robust point-to-plane Gauss-Newton updates of one 6-D pose."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.tracking.model import Observation, TrackedObject
from spot_pipeline.tracking.score import chromaticity


@dataclass
class RefineConfig:
    """How hard to refine: renders, Gauss-Newton steps per render, search windows, robustness."""

    renders: int = 2  # visible points are re-rendered this often
    iterations: int = 4  # Gauss-Newton steps per render
    window_px: tuple[int, ...] = (4, 3, 2, 1)  # search radius per step (the last repeats)
    cells: int = 36  # render resolution of the visible-point crop
    max_points: int = 400
    occlusion_m: float = 0.015  # observed this far in front of the model: something else hides it
    silhouette_weight: float = 0.5  # weight of the pull on model points that cover far background
    behind_m: float = 0.03  # observed this far behind the model: background where the model claims object
    silhouette_px: float = 12.0  # farthest a silhouette pull reaches
    colour_scale: float = 0.08  # chromaticity difference at which a correspondence's weight falls to 1/e
    edge_colour: float = 2.0  # ... and, in colour_scales past the typical one, where an outline's walk ends
    min_scale_m: float = 0.004  # floor of the Tukey scale
    damping: float = 0.02  # Tikhonov weight, relative to the data term, on rotation and translation
    # ... and on turns about the object's near-symmetry axis, which the depth of a body of revolution
    # cannot see: without it a pot's refinement drifts round and round its axis, a few degrees a frame.
    spin_damping: float = 0.3
    converged_rad: float = 5e-4  # a step smaller than this in rotation and converged_m in translation ends it
    converged_m: float = 1e-4


def _neighbour_offsets(radius: int) -> np.ndarray:
    step = max(radius // 2, 1)
    r = np.arange(-radius, radius + 1, step)
    du, dv = np.meshgrid(r, r)
    return np.stack([du.ravel(), dv.ravel()], axis=1)


def correspondences(
    obs: Observation, points_C: np.ndarray, radius: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each model point (M, 3) in the camera frame, the closest observed point within `radius`
    pixels of its projection (M, 3), whether one was found (M,) and its pixel (M, 2) as (v, u)."""
    w, h = obs.size
    z = np.maximum(points_C[:, 2], 1e-6)
    u = np.rint(points_C[:, 0] / z * obs.K[0, 0] + obs.K[0, 2]).astype(np.int64)
    v = np.rint(points_C[:, 1] / z * obs.K[1, 1] + obs.K[1, 2]).astype(np.int64)
    offsets = _neighbour_offsets(radius)
    uu = u[:, None] + offsets[None, :, 0]  # (M, O)
    vv = v[:, None] + offsets[None, :, 1]
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    uu, vv = np.clip(uu, 0, w - 1), np.clip(vv, 0, h - 1)
    candidates = obs.points_C[vv, uu]  # (M, O, 3)
    ok = inside & obs.valid[vv, uu]
    d2 = np.where(ok, np.sum((candidates - points_C[:, None, :]) ** 2, axis=-1), np.inf)
    best = np.argmin(d2, axis=1)
    found = np.isfinite(d2[np.arange(len(best)), best])
    rows = np.arange(len(best))
    pixels = np.stack([vv[rows, best], uu[rows, best]], axis=1)
    return candidates[rows, best].astype(np.float64), found, pixels


def overhang_targets(
    obs: Observation, points_C: np.ndarray, behind_m: float, max_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """For model points (M, 3) that project onto background seen far behind them, the nearest pixel
    where the observed depth is within the object's depth range, lifted at the point's own depth.

    This is the silhouette evidence: without it a cylinder seen from the side slides freely along
    its axis. Returns targets (M, 3) and which points have one (M,).
    """
    w, h = obs.size
    z = np.maximum(points_C[:, 2], 1e-6)
    u = np.rint(points_C[:, 0] / z * obs.K[0, 0] + obs.K[0, 2]).astype(np.int64)
    v = np.rint(points_C[:, 1] / z * obs.K[1, 1] + obs.K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    targets = points_C.copy()
    has = np.zeros(len(points_C), bool)
    if inside.sum() < 3:
        return targets, has
    uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    observed = obs.depth[vc, uc]
    over = inside & (observed > 0) & (observed > points_C[:, 2] + behind_m)
    if not over.any():
        return targets, has
    pad = int(max_px) + 1
    x0, y0 = max(int(u[inside].min()) - pad, 0), max(int(v[inside].min()) - pad, 0)
    x1, y1 = min(int(u[inside].max()) + pad + 1, w), min(int(v[inside].max()) + pad + 1, h)
    crop = obs.depth[y0:y1, x0:x1]
    lo, hi = points_C[:, 2].min() - behind_m, points_C[:, 2].max() + behind_m
    objectlike = (crop > lo) & (crop < hi)
    if not objectlike.any():
        return targets, has
    distance, labels = cv2.distanceTransformWithLabels(
        (~objectlike).astype(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL
    )
    nearest = np.argwhere(objectlike)  # label k is the k-th object-like pixel in raster order
    idx = np.nonzero(over)[0]
    lv, lu = vc[idx] - y0, uc[idx] - x0
    close = distance[lv, lu] <= max_px
    idx, lv, lu = idx[close], lv[close], lu[close]
    vv, uu = (nearest[labels[lv, lu] - 1] + [y0, x0]).T
    zz = points_C[idx, 2]
    targets[idx, 0] += (uu - u[idx]) / obs.K[0, 0] * zz
    targets[idx, 1] += (vv - v[idx]) / obs.K[1, 1] * zz
    has[idx] = True
    return targets, has


def edge_targets(
    obs: Observation,
    points_C: np.ndarray,
    outward: np.ndarray,
    behind_m: float,
    occlusion_m: float,
    max_px: int,
    chroma: np.ndarray | None = None,
    colour_tolerance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """For silhouette points (M, 3) with outward image directions (M, 2): where the observed surface
    ends when walking outwards (the depth jumps far behind), lifted at the point's own depth.

    The other half of the silhouette evidence: the object is seen beyond the model's outline.
    Walks that meet a nearer surface, a hole, or no edge within max_px give no target; with the
    points' model chromaticity (M, 3), so do walks that meet a colour farther than colour_tolerance
    from it (a hand holding the object, at its depth: the object does not go on there).
    """
    w, h = obs.size
    z = np.maximum(points_C[:, 2], 1e-6)
    u = points_C[:, 0] / z * obs.K[0, 0] + obs.K[0, 2]
    v = points_C[:, 1] / z * obs.K[1, 1] + obs.K[1, 2]
    steps = np.arange(1, max_px + 1)
    uu = np.rint(u[:, None] + outward[:, None, 0] * steps).astype(np.int64)  # (M, S)
    vv = np.rint(v[:, None] + outward[:, None, 1] * steps).astype(np.int64)
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    vc, uc = np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)
    depth = obs.depth[vc, uc]
    valid = inside & (depth > 0)
    # The depth of the last valid pixel before each step (the model point's own depth at the start):
    # an edge is a jump from there, not a surface that recedes smoothly, like a table seen obliquely.
    index = np.broadcast_to(np.arange(max_px)[None, :], depth.shape)
    last = np.maximum.accumulate(np.where(valid, index, -1), axis=1)
    previous = np.concatenate([np.full((len(z), 1), -1), last[:, :-1]], axis=1)
    before = np.where(previous >= 0, np.take_along_axis(depth, np.maximum(previous, 0), axis=1), z[:, None])
    jump = valid & (depth > before + behind_m)
    on_object = valid & ~jump & (np.abs(depth - z[:, None]) < behind_m)
    if chroma is not None and obs.rgb is not None:
        seen = chromaticity(obs.rgb[vc, uc] / 255.0)  # (M, S, 3)
        on_object &= np.abs(seen - chroma[:, None]).sum(axis=-1) <= colour_tolerance
    blocked = ~inside | (valid & ~jump & ~on_object)
    first_jump = np.where(jump.any(axis=1), np.argmax(jump, axis=1), max_px)
    first_blocked = np.where(blocked.any(axis=1), np.argmax(blocked, axis=1), max_px)
    has = (first_jump < max_px) & (first_jump < first_blocked)
    # The edge lies between the last object pixel before the jump and the jump (the sensor drops
    # pixels at edges, so there may be holes in between); steps start one pixel out.
    last_on = np.max(np.where(on_object & (index < first_jump[:, None]), index, -1), axis=1)
    travel = np.where(last_on >= 0, (last_on + first_jump) / 2 + 1.0, 0.5)
    targets = points_C.copy()
    targets[:, 0] += np.where(has, outward[:, 0] * travel / obs.K[0, 0] * z, 0.0)
    targets[:, 1] += np.where(has, outward[:, 1] * travel / obs.K[1, 1] * z, 0.0)
    return targets, has


def gauss_newton_step(
    points_C: np.ndarray,
    normals_C: np.ndarray,
    targets_C: np.ndarray,
    weights: np.ndarray,
    centre_C: np.ndarray,
    radius: float,
    damping: float,
    spin_axis_C: np.ndarray | None = None,
    spin_damping: float = 0.0,
) -> np.ndarray:
    """One damped point-to-plane step δ = (ω, v): rotation about the object's centre, then translation;
    turns about `spin_axis_C` (3,) are damped more, by `spin_damping`."""
    residual = np.sum(normals_C * (targets_C - points_C), axis=1)  # (M,)
    J = np.concatenate([np.cross(points_C - centre_C, normals_C), normals_C], axis=1)  # (M, 6)
    Jw = J * weights[:, None]
    H = J.T @ Jw
    total = max(weights.sum(), 1.0)
    H += damping * total * np.diag([radius**2] * 3 + [1.0] * 3)
    if spin_axis_C is not None:
        H[:3, :3] += spin_damping * total * radius**2 * np.outer(spin_axis_C, spin_axis_C)
    return np.linalg.solve(H, Jw.T @ residual)


def apply_step(X_CO: np.ndarray, delta: np.ndarray, centre_O: np.ndarray) -> np.ndarray:
    """X_CO moved by δ: rotated by ω about the object's centre (camera axes), then translated by v."""
    R_delta = Rotation.from_rotvec(delta[:3]).as_matrix()
    centre_C = X_CO[:3, :3] @ centre_O + X_CO[:3, 3]
    out = X_CO.copy()
    out[:3, :3] = R_delta @ X_CO[:3, :3]
    out[:3, 3] = R_delta @ (X_CO[:3, 3] - centre_C) + centre_C + delta[3:]
    return out


def tukey(residual: np.ndarray, scale: float) -> np.ndarray:
    """Tukey biweight weights for residuals at a scale (4.685 σ)."""
    x = residual / (4.685 * scale)
    return np.where(np.abs(x) < 1, (1 - x**2) ** 2, 0.0)


@dataclass
class RefineResult:
    """A refined pose and how the last step went."""

    X_CO: np.ndarray
    inliers: int
    points: int
    residual_m: float


def refine(
    obs: Observation,
    obj: TrackedObject,
    X_CO: np.ndarray,
    config: RefineConfig | None = None,
    rng: np.random.Generator | None = None,
) -> RefineResult:
    """Refine X_CO against the observed depth; points hidden behind nearer surfaces (a hand) are dropped."""
    config = config or RefineConfig()
    rng = rng or np.random.default_rng(0)
    X = np.array(X_CO, np.float64)
    spin_axis_O = obj.spin_axis.direction if config.spin_damping > 0 else None
    step = 0
    inliers, count, spread = 0, 0, 0.0
    for _ in range(config.renders):
        view = obj.visible_points(obs.K, X, config.cells)
        if len(view.points_O) < 12:
            break
        if len(view.points_O) > config.max_points:
            inner = np.nonzero(~view.edge)[0]
            room = max(config.max_points - int(view.edge.sum()), 0)
            picked = rng.choice(inner, min(room, len(inner)), replace=False)
            view = view.subset(np.sort(np.concatenate([np.nonzero(view.edge)[0], picked])))
        points_O, normals_O = view.points_O, view.normals_O
        use_colour = view.colours is not None and obs.rgb is not None and config.colour_scale > 0
        model_chroma = chromaticity(view.colours) if use_colour else None
        for _ in range(config.iterations):
            radius = config.window_px[min(step, len(config.window_px) - 1)]
            step += 1
            R, t = X[:3, :3], X[:3, 3]
            points_C = points_O @ R.T + t
            normals_C = normals_O @ R.T
            targets, found, pixels = correspondences(obs, points_C, radius)
            if found.sum() < 12:
                break
            along = targets[:, 2] - points_C[:, 2]  # < 0: observed in front of the model
            hidden = obs.behind_others(points_C)  # behind another tracked object (a plant in its vase)
            occluded = (along < -config.occlusion_m) | hidden
            use = found & ~occluded
            if use.sum() < 12:
                break
            residual = np.sum(normals_C * (targets - points_C), axis=1)
            mad = np.median(np.abs(residual[use] - np.median(residual[use])))
            scale = max(1.4826 * mad, config.min_scale_m)
            weights = np.where(use, tukey(residual, scale), 0.0)
            edge_chroma, edge_tolerance = None, 0.0
            if use_colour:
                # A hand touching the object sits at its depth; its colour tells it apart.
                observed = chromaticity(obs.rgb[pixels[:, 0], pixels[:, 1]] / 255.0)
                difference = np.abs(observed - model_chroma).sum(axis=1)
                # Relative to the typical difference, so a colour cast of the whole mesh does not matter.
                typical = float(np.median(difference[use]))
                excess = np.maximum(difference - typical, 0.0)
                weights *= np.exp(-((excess / config.colour_scale) ** 2))
                edge_chroma, edge_tolerance = model_chroma, typical + config.edge_colour * config.colour_scale
            rows_P, rows_N, rows_T, rows_W = points_C, normals_C, targets, weights
            if config.silhouette_weight > 0:
                pulled, has = overhang_targets(obs, points_C, config.behind_m, config.silhouette_px)
                edge_pulled, edge_has = edge_targets(
                    obs,
                    points_C,
                    view.outward,
                    config.behind_m,
                    config.occlusion_m,
                    int(config.silhouette_px),
                    edge_chroma,
                    edge_tolerance,
                )
                edge_has &= view.edge & ~has & ~hidden
                pulled[edge_has], has = edge_pulled[edge_has], has | edge_has
                if has.any():
                    offset = pulled[has] - points_C[has]
                    direction = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-9)
                    rows_P = np.concatenate([points_C, points_C[has]])
                    rows_N = np.concatenate([normals_C, direction])
                    rows_T = np.concatenate([targets, pulled[has]])
                    rows_W = np.concatenate([weights, np.full(int(has.sum()), config.silhouette_weight)])
            delta = gauss_newton_step(
                rows_P,
                rows_N,
                rows_T,
                rows_W,
                R @ obj.centre_O + t,
                obj.radius,
                config.damping,
                None if spin_axis_O is None else R @ spin_axis_O,
                config.spin_damping,
            )
            X = apply_step(X, delta, obj.centre_O)
            inliers, count = int((weights > 0).sum()), len(points_O)
            spread = float(np.sqrt(np.average(residual**2, weights=weights + 1e-12)))
            if (
                np.linalg.norm(delta[:3]) < config.converged_rad
                and np.linalg.norm(delta[3:]) < config.converged_m
            ):
                return RefineResult(X, inliers, count, spread)  # converged: no need to render again
    return RefineResult(X, inliers, count, spread)
