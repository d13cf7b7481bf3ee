"""Finding a lost object again anywhere in the frame by its colours (no table needed: it may be in a hand)."""

from __future__ import annotations

import cv2
import numpy as np

from spot_pipeline.tracking.model import Observation, TrackedObject

BINS = (30, 32)  # hue, saturation


def _hue_saturation(rgb_uint8: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb_uint8.reshape(-1, 1, 3), cv2.COLOR_RGB2HSV).reshape(-1, 3)[:, :2]


def colour_histogram(obj: TrackedObject) -> np.ndarray | None:
    """Normalised hue-saturation histogram (30, 32) of the mesh's vertex colours, or None without colours."""
    colours = obj.renderer.vertex_colours
    if colours is None:
        return None
    return _histogram(_hue_saturation(np.clip(colours * 255, 0, 255).astype(np.uint8)))


def _histogram(hs: np.ndarray) -> np.ndarray:
    """Normalised hue-saturation histogram (30, 32) of HSV pairs (N, 2)."""
    hist, _, _ = np.histogram2d(hs[:, 0], hs[:, 1], bins=BINS, range=((0, 180), (0, 256)))
    # Shading and the camera shift saturation and hue a little: spread each bin to its neighbours.
    hist = cv2.GaussianBlur(hist.astype(np.float32), (0, 0), 1.5, borderType=cv2.BORDER_REPLICATE)
    return hist / max(float(hist.sum()), 1e-9)


def _bins(hs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The histogram bin (hue, saturation) of each HSV pair (N, 2)."""
    hi = np.minimum((hs[:, 0].astype(int) * BINS[0]) // 180, BINS[0] - 1)
    si = np.minimum((hs[:, 1].astype(int) * BINS[1]) // 256, BINS[1] - 1)
    return hi, si


def foreground_posterior(rgb_uint8: np.ndarray, foreground: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Per pixel of an image (H, W, 3), how likely its colour belongs to the foreground pixels' colours
    rather than the background pixels' (hue-saturation histograms of each), in [0, 1] (H, W)."""
    hs = _hue_saturation(rgb_uint8)
    fg, bg = _histogram(hs[foreground.ravel()]), _histogram(hs[background.ravel()])
    hi, si = _bins(hs)
    p_fg, p_bg = fg[hi, si], bg[hi, si]
    return (p_fg / np.maximum(p_fg + p_bg, 1e-9)).reshape(foreground.shape)


def colour_candidates(
    obs: Observation, obj: TrackedObject, model_hist: np.ndarray, count: int = 2
) -> list[np.ndarray]:
    """Masks (H, W) of the image regions most like the object in colour and of about its size, best first."""
    h, w = obs.depth.shape
    hs = _hue_saturation(obs.rgb)
    frame_hist, _, _ = np.histogram2d(hs[:, 0], hs[:, 1], bins=BINS, range=((0, 180), (0, 256)))
    ratio = model_hist / np.maximum(frame_hist / frame_hist.sum(), 1e-6)
    hi, si = _bins(hs)
    likely = np.minimum(ratio[hi, si], 1.0).reshape(h, w).astype(np.float32)
    likely = cv2.GaussianBlur(likely, (5, 5), 1.0)
    region = ((likely > 0.5) & obs.valid).astype(np.uint8)
    region = cv2.morphologyEx(region, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) & obs.valid  # bands, dots
    n, labels, stats, _ = cv2.connectedComponentsWithStats(region, connectivity=8)
    scored = []
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA]
        if area < 20:
            continue
        inside = labels == k
        z = float(np.median(obs.depth[inside]))
        expected = np.pi * (obs.K[0, 0] * obj.radius / z) ** 2 * 0.5  # about half the bounding disc shows
        fit = min(area / expected, expected / area)
        if fit > 0.1:
            scored.append((float(likely[inside].mean()) * fit, inside))
    scored.sort(key=lambda item: -item[0])
    return [mask for _, mask in scored[:count]]
