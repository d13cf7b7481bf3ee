"""Turns about a near-symmetry axis: a mug whose handle was hidden in frame 0 is fixed once it shows."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert
from spot_pipeline.render import crop_intrinsics, square_box
from spot_pipeline.tracking.model import Axis, Observation, TrackedObject
from spot_pipeline.tracking.redetect import foreground_posterior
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


DEPTH_AGREE_M = 0.012  # observed within this of a turn's render: that turn puts the object there
BEHIND_M = 0.03  # observed this far behind a turn's render: background where the turn claims object
OCCLUDED_M = 0.02  # observed this far in front of every turn's render: something else hides the object
COARSE_CELLS, FINE_CELLS = 40, 64  # crop resolutions of the first scoring of every turn and the finer one
# A pixel's chromaticity may differ from the mesh's by this much more than the view's typical difference.
COLOUR_TOLERANCE = 0.12
# A turn whose silhouette is this much likelier than the pose's, on the pixels where the two differ (by
# the colours of the object and of what is round it), explains the view better: a thin handle's depth
# is smoothed into the table behind it, but its colour is not.
REGION_GAIN = 0.3
MIN_DIFFERING = 0.02  # of the pose's rendered pixels: fewer differing, and the turns look the same
# A turn that moves no part of the surface (at the 95th percentile) farther than this off itself leaves the
# shape as it was (a box turned round): its silhouette differs only by the scan's errors and cannot judge it.
SAME_SHAPE_M = 0.005
DEPTH_SLACK = 0.02  # on the fine score, a turn chosen by its silhouette may fit the depth this much worse
# The pose's turn is seen when every turn at least this far from it that shows differently is less likely.
EVIDENT_TURN_DEG = 45.0


@dataclass
class SpinCheck:
    """What one look at the turns about an object's near-symmetry axis found."""

    X_CO: np.ndarray | None  # a turned pose that explains the view clearly better, or None
    turn: int  # which of the turns it is (1 … steps - 1), 0 for none
    # Whether the view shows the pose's turn: every turn a quarter-turn or more away that would show
    # differently (a handle elsewhere) has a clearly less likely silhouette. A mug with its handle
    # hidden behind it does not.
    evident: bool = False


def _colour_agrees(rendered: np.ndarray, observed: np.ndarray, at_depth: np.ndarray) -> np.ndarray:
    """Where a render's colours (B, H, W, 3) match the observed ones (H, W, 3), both in [0, 1].

    Judged against the typical difference over the pixels at the right depth, pooled over all turns so
    that no turn gains by it: a scanned mesh's colours carry the scan's light and the phone's white
    balance drifts, a cast over the whole object that an absolute threshold took for a mismatch
    almost everywhere (a mug's hidden handle stayed hidden).
    """
    difference = np.abs(chromaticity(rendered) - chromaticity(observed)[None]).sum(axis=-1)
    typical = float(np.median(difference[at_depth])) if at_depth.any() else 0.0
    return difference < typical + COLOUR_TOLERANCE


def _scores(obs: Observation, obj: TrackedObject, candidates: np.ndarray, box, cells: int) -> np.ndarray:
    """How well each turned pose explains the view: the share of the object's observed pixels it covers
    at the right depth and colour, less the share of its pixels where background shows far behind.

    The object's observed pixels are those at a depth and colour that some turn renders there, so a
    hand over the handle (wrong colour) or the table (wrong depth) count for no turn. Depth on a ramp
    smoothed over an edge counts for none either: a thin handle's depth is mostly such a ramp into
    the table behind it, and read as measured it says background where the handle is.
    """
    K_crop = crop_intrinsics(obs.K, box, (cells, cells))
    rendered = obj.renderer.render(K_crop, candidates, (cells, cells), colours=obs.rgb is not None)
    depth_o = sample_crop(obs.surface_depth, box, cells)
    seen = rendered.depth > 0  # (B, H, W)
    if not seen.any():
        return np.zeros(len(candidates))
    agrees = seen & (np.abs(depth_o[None] - rendered.depth) < DEPTH_AGREE_M)
    if obs.rgb is not None and rendered.colour is not None:
        rgb_o = sample_crop(obs.rgb, box, cells).astype(np.float32) / 255.0
        agrees &= _colour_agrees(rendered.colour, rgb_o, agrees)
    observed = agrees.any(axis=0)
    explained = (agrees & observed[None]).sum(axis=(1, 2)) / max(int(observed.sum()), 1)
    behind = seen & (depth_o[None] > rendered.depth + BEHIND_M)
    contradicted = behind.sum(axis=(1, 2)) / np.maximum(seen.sum(axis=(1, 2)), 1)
    return explained - contradicted


def _moves_a_part(obj: TrackedObject, X_a: np.ndarray, X_b: np.ndarray) -> bool:
    """Whether pose X_b puts some part of the surface more than SAME_SHAPE_M off where pose X_a has
    surface (a handle turned elsewhere), at the 95th percentile of the surface samples."""
    points, tree = obj.surface_tree
    X_ab = invert(X_a) @ X_b
    moved = points @ X_ab[:3, :3].T + X_ab[:3, 3]
    return float(np.percentile(tree.query(moved)[0], 95)) > SAME_SHAPE_M


def best_spin(
    obs: Observation,
    obj: TrackedObject,
    X_CO: np.ndarray,
    axis: Axis,
    steps: int = 24,
    finalists: int = 3,
    margin: float = 0.12,
    refine_config: RefineConfig | None = None,
) -> SpinCheck:
    """A turned pose that explains the view clearly better than X_CO, if any, and whether the view
    shows X_CO's turn. Every turn is scored as it is; the best few are refined and scored again finer."""
    box = obj.box(obs.K, X_CO, pad=0.15)
    if box is None:
        return SpinCheck(None, 0)
    box = square_box(box)
    candidates = spun(X_CO, axis, np.arange(steps) * 2 * np.pi / steps)
    # A body of revolution turned in place needs no refit to be scored.
    first = _scores(obs, obj, candidates, box, COARSE_CELLS)
    order = [0] + [int(k) for k in np.argsort(-first) if k != 0][:finalists]
    # A turn that shows a thin part where the image does may fit the depth no better than others: the
    # turns whose silhouettes are likelier than the pose's join the finalists.
    gains = _silhouette_gains(obs, obj, candidates, box, COARSE_CELLS)
    evident = _evident(gains)
    order += [int(k) for k in np.argsort(-gains) if k not in order and gains[k] > 0][:finalists]
    full = refine_config or RefineConfig(renders=2, iterations=3, window_px=(3, 2, 1))
    final = np.stack([candidates[0]] + [refine(obs, obj, candidates[k], full).X_CO for k in order[1:]])
    second = _scores(obs, obj, final, box, FINE_CELLS)
    winner = int(np.argmax(second))
    if winner != 0 and second[winner] >= second[0] + margin:
        return SpinCheck(final[winner], order[winner])
    gains = _silhouette_gains(obs, obj, final, box, FINE_CELLS)
    gains[second < second[0] - DEPTH_SLACK] = -np.inf
    winner = int(np.argmax(gains))
    if winner == 0 or gains[winner] < REGION_GAIN:
        return SpinCheck(None, 0, evident)
    return SpinCheck(final[winner], order[winner])


def _evident(gains: np.ndarray) -> bool:
    """Whether the silhouette gains (steps,) of the turns round the pose show its turn (`SpinCheck`)."""
    steps = len(gains)
    away = np.minimum(np.arange(steps), steps - np.arange(steps)) * 360.0 / steps >= EVIDENT_TURN_DEG
    shown = away & (gains != 0)  # a turn whose silhouette hardly differs says nothing
    return bool(shown.sum() >= away.sum() / 2 and np.all(gains[shown] <= -REGION_GAIN))


def _silhouette_gains(
    obs: Observation, obj: TrackedObject, candidates: np.ndarray, box, cells: int
) -> np.ndarray:
    """Per turned pose (B,), how much likelier its silhouette is than the first pose's on the pixels where
    the two differ, by the colours of the object (where the first pose's render agrees with the depth)
    and of the background round the turns: 1 when every differing pixel says so, -1 when none does.

    Pixels where something nearer hides both (a hand round the handle) say nothing and are left out; a
    turn differing on too few pixels gets 0.
    """
    gains = np.zeros(len(candidates))
    if obs.rgb is None:
        return gains
    K_crop = crop_intrinsics(obs.K, box, (cells, cells))
    depth_r = obj.renderer.render(K_crop, candidates, (cells, cells)).depth  # (B, H, W)
    depth_o = sample_crop(obs.depth, box, cells)
    covered = depth_r > 0
    object_seen = covered[0] & (np.abs(depth_o - depth_r[0]) < DEPTH_AGREE_M)
    background = ~cv2.dilate(covered.any(axis=0).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if object_seen.sum() < 20 or background.sum() < 20:
        return gains
    likely = foreground_posterior(sample_crop(obs.rgb, box, cells), object_seen, background)
    agree = np.where(covered, likely[None], 1.0 - likely[None])  # (B, H, W)
    nearest = np.where(covered, depth_r, np.inf).min(axis=0)
    hidden = (depth_o > 0) & (depth_o < nearest - OCCLUDED_M)
    for k in range(1, len(candidates)):
        differ = (covered[k] ^ covered[0]) & ~hidden
        enough = differ.sum() >= MIN_DIFFERING * covered[0].sum()
        if enough and _moves_a_part(obj, candidates[0], candidates[k]):
            gains[k] = float((agree[k] - agree[0])[differ].mean())
    return gains


def turn_gain(obs: Observation, obj: TrackedObject, X_CO: np.ndarray, X_turned: np.ndarray) -> float:
    """How much better X_turned explains the view than X_CO, on the turn checks' fine score.

    The depth fit alone cannot judge a turn: it averages over the rendered pixels only, and a scanned
    handle, blobby and seen through depth smoothed over its edges, fits worse than the body that hides
    it, so turning a visible handle out of sight raises the fit.
    """
    box = obj.box(obs.K, X_CO, pad=0.15)
    if box is None:
        return 0.0
    scores = _scores(obs, obj, np.stack([X_CO, X_turned]), square_box(box), FINE_CELLS)
    return float(scores[1] - scores[0])
