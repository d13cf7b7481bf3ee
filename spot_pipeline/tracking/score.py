"""Render-and-compare scores: how well a posed mesh explains the observed depth, mask and colours."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spot_pipeline.render import crop_intrinsics
from spot_pipeline.tracking.model import Observation, TrackedObject, hidden_by

OCCLUSION_M = 0.02  # observed this far in front of the model: something else is in front (a hand)
INLIER_M = 0.012  # observed within this of the model: the model explains the pixel
WHITE_BALANCE_RANGE = (2 / 3, 3 / 2)  # how far a channel's gain may move relative to the others
DARK = 0.1  # a pixel whose channels sum below this has too little light to tell its colour's cast


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """Colour with the brightness divided out (…, 3), so shading matters less than hue."""
    rgb = np.asarray(rgb, np.float32)
    return rgb / (rgb.sum(axis=-1, keepdims=True) + 1e-3)


def balanced(colour_r: np.ndarray, rgb_o: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Renders' colours (B, H, W, 3) with each render's channels scaled by the colour cast between it and
    the observation (H, W, 3) over the pixels it explains (B, H, W): a scan keeps the white balance of its
    own video and the phone's drifts, a cast over the whole object that no pose explains better than
    another.

    The cast is the median over pixels of each pixel's log ratio of observed to rendered colour with its
    mean over the channels taken out: shading scales a pixel's three channels alike, a cast does not,
    and a median of whole channels would mix the pixels of a label's different colours. It is bounded
    by what a white balance does (WHITE_BALANCE_RANGE), so that it cannot turn a red mesh green.
    """
    out = colour_r.copy()
    low, high = np.log(WHITE_BALANCE_RANGE)
    lit = (colour_r.sum(axis=-1) > DARK) & (rgb_o.sum(axis=-1) > DARK)[None] & seen  # (B, H, W)
    log_ratio = np.log(rgb_o + 1e-2)[None] - np.log(colour_r + 1e-2)  # (B, H, W, 3)
    log_ratio -= log_ratio.mean(axis=-1, keepdims=True)
    for b in np.nonzero(lit.sum(axis=(1, 2)) >= 8)[0]:
        log_gain = np.median(log_ratio[b][lit[b]], axis=0)
        out[b] *= np.exp(np.clip(log_gain - log_gain.mean(), low, high))
    return out


@dataclass
class Comparison:
    """Per-pose agreement between renders and one observation (each (B,))."""

    depth_fit: np.ndarray  # share of the visible rendered pixels whose observed depth agrees
    visible: np.ndarray  # share of the rendered pixels not hidden behind something nearer
    silhouette: np.ndarray  # IoU of the rendered mask with the observed mask (1 without a mask)
    colour: np.ndarray  # colour agreement on the rendered pixels (1 without colours)
    pixels: np.ndarray  # rendered pixels

    @property
    def value(self) -> np.ndarray:
        """One number to rank poses by (higher is better)."""
        return self.depth_fit * np.sqrt(np.maximum(self.visible, 0.05)) + self.silhouette + 0.5 * self.colour


def compare(
    depth_r: np.ndarray,
    depth_o: np.ndarray,
    colour_r=None,
    rgb_o=None,
    mask_o=None,
    occluder_o=None,
    inside_o=None,
    inlier_m: float = INLIER_M,
    occlusion_m: float = OCCLUSION_M,
    strict: bool = False,
) -> Comparison:
    """Compare renders (B, H, W) with an observation (H, W) sampled on the same pixels; occluder_o (H, W)
    is the rendered depth of the other tracked objects, whose nearer pixels count as hiding the model;
    inside_o (H, W) says which pixels lie inside the image. `strict` (for taking a lost object back)
    also gives the other objects the pixels where the model would lie on their surface."""
    rendered = depth_r > 0  # (B, H, W)
    valid = depth_o > 0
    diff = depth_o[None] - depth_r
    measured = rendered & valid[None]
    occluded = measured & (diff < -occlusion_m)
    if occluder_o is not None:
        # Pixels another tracked object is rendered over, and nearer, hide the model.
        occluded |= measured & hidden_by(occluder_o[None], depth_r)
        if strict:
            # Where the model would lie on another object's surface and the depth seen is that surface,
            # the pixel is the other object's, not evidence for a pose flat against it (a lost plate
            # "found" on the oven's front). Not while tracking: a pot in its vase touches the vase too.
            on_other = (occluder_o > 0) & (np.abs(depth_o - occluder_o) < inlier_m)
            occluded |= measured & on_other[None] & (np.abs(depth_r - occluder_o[None]) < inlier_m)
    seen = measured & ~occluded
    n_rendered = rendered.sum(axis=(1, 2))
    n_seen = seen.sum(axis=(1, 2))
    cost = np.where(seen, np.minimum(np.abs(diff) / inlier_m, 1.0) ** 2, 0.0).sum(axis=(1, 2))
    depth_fit = np.where(n_seen > 0, 1.0 - cost / np.maximum(n_seen, 1), 0.0)
    visible = n_seen / np.maximum(measured.sum(axis=(1, 2)), 1)
    if mask_o is not None:
        # Off the image nothing was observed: a render reaching past the border is not wrong there.
        framed = rendered if inside_o is None else rendered & inside_o[None]
        union = (framed | mask_o[None]).sum(axis=(1, 2))
        silhouette = (framed & mask_o[None]).sum(axis=(1, 2)) / np.maximum(union, 1)
    else:
        silhouette = np.ones(len(depth_r))
    if colour_r is not None and rgb_o is not None:
        observed = rgb_o / 255.0
        balanced_r = balanced(colour_r, observed, seen)
        error = np.abs(chromaticity(balanced_r) - chromaticity(observed)[None]).sum(axis=-1)
        agree = np.where(seen, 1.0 - np.minimum(error / 0.15, 1.0), 0.0).sum(axis=(1, 2))
        colour = agree / np.maximum(n_seen, 1)
    else:
        colour = np.ones(len(depth_r))
    return Comparison(depth_fit, visible, silhouette, colour, n_rendered)


def sample_crop(image: np.ndarray, box: tuple[float, float, float, float], cells: int) -> np.ndarray:
    """Nearest-pixel samples of an image at the centres of a cells × cells grid over box."""
    x0, y0, x1, y1 = box
    h, w = image.shape[:2]
    centres = (np.arange(cells) + 0.5) / cells
    u = np.clip(np.rint(x0 - 0.5 + centres * (x1 - x0)), 0, w - 1).astype(np.int64)
    v = np.clip(np.rint(y0 - 0.5 + centres * (y1 - y0)), 0, h - 1).astype(np.int64)
    out = image[v[:, None], u[None, :]]
    off = ((u < 0) | (u >= w))[None, :] | ((v < 0) | (v >= h))[:, None]
    return np.where(off[..., None] if out.ndim == 3 else off, 0, out)


def inside_crop(obs: Observation, box: tuple[float, float, float, float], cells: int) -> np.ndarray:
    """(cells, cells) bool: which samples of a crop grid over box fall inside the image."""
    return sample_crop(np.ones(obs.depth.shape, bool), box, cells).astype(bool)


def score_poses(
    obs: Observation,
    obj: TrackedObject,
    X_CO: np.ndarray,
    box: tuple[float, float, float, float],
    cells: int = 48,
    use_colour: bool = True,
    chunk: int = 128,
) -> Comparison:
    """Render-and-compare of poses (B, 4, 4) in one image region, at cells × cells."""
    K_crop = crop_intrinsics(obs.K, box, (cells, cells))
    depth_o = sample_crop(obs.depth, box, cells)
    mask_o = None if obs.mask is None else sample_crop(obs.mask, box, cells).astype(bool)
    rgb_o = None if obs.rgb is None or not use_colour else sample_crop(obs.rgb, box, cells).astype(np.float32)
    occluder_o = None if obs.occluder is None else sample_crop(obs.occluder, box, cells)
    inside_o = inside_crop(obs, box, cells)
    parts = []
    for start in range(0, len(X_CO), chunk):
        r = obj.renderer.render(
            K_crop, X_CO[start : start + chunk], (cells, cells), colours=rgb_o is not None
        )
        parts.append(compare(r.depth, depth_o, r.colour, rgb_o, mask_o, occluder_o, inside_o))
    return Comparison(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in Comparison.__dataclass_fields__)
    )


def confidence(
    obs: Observation, obj: TrackedObject, X_CO: np.ndarray, strict: bool = False
) -> tuple[float, float, np.ndarray]:
    """(depth fit, visible share, rendered depth (H, W)) of one pose at the image's own resolution."""
    depth_r = obj.render_in_image(obs.K, X_CO, obs.size)
    if not (depth_r > 0).any():
        return 0.0, 0.0, depth_r
    c = compare(depth_r[None], obs.depth, occluder_o=obs.occluder, strict=strict)
    return float(c.depth_fit[0]), float(c.visible[0]), depth_r
