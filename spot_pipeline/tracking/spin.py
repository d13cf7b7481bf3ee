"""Turns about a near-symmetry axis: a mug whose handle was hidden in frame 0 is fixed once it shows."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.render import crop_intrinsics, square_box
from spot_pipeline.tracking.model import Axis, Observation, TrackedObject
from spot_pipeline.tracking.refine import RefineConfig, refine
from spot_pipeline.tracking.score import chromaticity, sample_crop


def spun(X_CO: np.ndarray, axis: Axis, angles: np.ndarray) -> np.ndarray:
    """X_CO turned about the axis, one pose per angle (A, 4, 4)."""
    out = np.tile(X_CO, (len(angles), 1, 1))
    for k, angle in enumerate(angles):
        turn = np.eye(4)
        turn[:3, :3] = Rotation.from_rotvec(axis.direction * angle).as_matrix()
        turn[:3, 3] = axis.point - turn[:3, :3] @ axis.point
        out[k] = X_CO @ turn
    return out


def _scores(obs: Observation, obj: TrackedObject, candidates: np.ndarray, box, cells: int) -> np.ndarray:
    """How well each turned pose explains the view: the share of the object's observed pixels it covers
    at the right depth and colour, less the share of its pixels where background shows far behind.

    The object's observed pixels are those at a depth and colour that some turn renders there, so a
    hand over the handle (wrong colour) or the table (wrong depth) count for no turn.
    """
    K_crop = crop_intrinsics(obs.K, box, (cells, cells))
    rendered = obj.renderer.render(K_crop, candidates, (cells, cells), colours=obs.rgb is not None)
    depth_o = sample_crop(obs.depth, box, cells)
    seen = rendered.depth > 0  # (B, H, W)
    if not seen.any():
        return np.zeros(len(candidates))
    agrees = seen & (np.abs(depth_o[None] - rendered.depth) < 0.012)
    if obs.rgb is not None and rendered.colour is not None:
        rgb_o = sample_crop(obs.rgb, box, cells).astype(np.float32) / 255.0
        agrees &= np.abs(chromaticity(rendered.colour) - chromaticity(rgb_o)[None]).sum(axis=-1) < 0.12
    observed = agrees.any(axis=0)
    explained = (agrees & observed[None]).sum(axis=(1, 2)) / max(int(observed.sum()), 1)
    behind = seen & (depth_o[None] > rendered.depth + 0.03)
    contradicted = behind.sum(axis=(1, 2)) / np.maximum(seen.sum(axis=(1, 2)), 1)
    return explained - contradicted


def best_spin(
    obs: Observation,
    obj: TrackedObject,
    X_CO: np.ndarray,
    axis: Axis,
    steps: int = 24,
    finalists: int = 3,
    margin: float = 0.12,
    refine_config: RefineConfig | None = None,
) -> tuple[np.ndarray | None, int]:
    """A turned pose that explains the view clearly better than X_CO and which turn it is (1 … steps-1),
    or (None, 0). Every turn is scored as it is; the best few are refined and scored again finer."""
    box = obj.box(obs.K, X_CO, pad=0.15)
    if box is None:
        return None, 0
    box = square_box(box)
    candidates = spun(X_CO, axis, np.arange(steps) * 2 * np.pi / steps)
    first = _scores(obs, obj, candidates, box, 40)  # a body of revolution turned in place needs no refit
    order = [0] + [int(k) for k in np.argsort(-first) if k != 0][:finalists]
    full = refine_config or RefineConfig(renders=2, iterations=3, window_px=(3, 2, 1))
    final = np.stack([candidates[0]] + [refine(obs, obj, candidates[k], full).X_CO for k in order[1:]])
    second = _scores(obs, obj, final, box, 64)
    winner = int(np.argmax(second))
    if winner == 0 or second[winner] < second[0] + margin:
        return None, 0
    return final[winner], order[winner]
