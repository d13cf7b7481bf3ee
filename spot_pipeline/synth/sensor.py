"""The iPhone sensors: LiDAR depth with its noise, flying pixels, dropouts and confidence; RGB noise."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class DepthNoise:
    """Parameters of the LiDAR depth model."""

    sigma_base_m: float = 0.0015  # σ(z) = base + quad · z²
    sigma_quad: float = 0.0025
    edge_jump_m: float = 0.02  # a depth spread within a pixel above this marks an edge
    dropout_at_edges: float = 0.35
    max_holes: int = 3
    max_range_m: float = 5.0
    # The phone model (`phone()`): ARKit's depth map is a smoothed fusion of a sparse LiDAR grid, so
    # edges are ramps over about a degree of view; dark and mirror-like surfaces return too little light.
    edge_smoothing_deg: float = 0.0  # Gaussian sigma of the smoothing across edges, as a view angle
    dark_reflectance: float = 0.0  # linear albedo below which returns fade out (dropouts, low confidence)
    glare_dropout: float = 0.0  # dropout probability on a surface as mirror-like as polished metal

    @classmethod
    def phone(cls) -> DepthNoise:
        """The LiDAR depth as an iPhone app records it: smoothed edges, dark and shiny dropouts."""
        return cls(edge_smoothing_deg=0.35, dark_reflectance=0.035, glare_dropout=0.6)

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Standard deviation of the depth noise at depth z (metres)."""
        return self.sigma_base_m + self.sigma_quad * z**2


def lidar_depth(
    fine_depth: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    model: DepthNoise,
    reflectance: np.ndarray | None = None,
    glare: np.ndarray | None = None,
    focal_px: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sensor depth (h, w) float32 metres (0 = invalid, millimetre steps) and confidence 0/1/2.

    `fine_depth` is the true z-depth seen by the RGB camera at a finer resolution; each LiDAR
    pixel averages its footprint, so pixels straddling an edge get in-between depths, the
    flying pixels of the real sensor. The phone model also takes the surfaces' linear albedo
    luminance and glare at the fine resolution, and the depth map's focal length (pixels).
    """
    w, h = size
    fine = fine_depth.astype(np.float32)
    valid = (fine > 0).astype(np.float32)
    area = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
    mean = cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA)
    z = np.where(area > 0, mean / np.maximum(area, 1e-6), 0.0)
    k = max(int(np.ceil(fine.shape[1] / w)), 1) + 1
    kernel = np.ones((k, k), np.uint8)
    far = np.where(fine > 0, fine, 1e3).astype(np.float32)
    spread_fine = cv2.dilate(fine, kernel) - cv2.erode(far, kernel)
    spread = cv2.resize(spread_fine, (w, h), interpolation=cv2.INTER_NEAREST)
    spread[area < 0.999] = np.inf
    if model.edge_smoothing_deg > 0 and focal_px is not None:
        z = _smooth_across_edges(z, area > 0, focal_px * np.tan(np.radians(model.edge_smoothing_deg)))

    white = rng.standard_normal((h, w), dtype=np.float32)
    correlated = cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), 2.0) * 2.5
    noisy = z + model.sigma(z) * (0.8 * white + 0.6 * correlated)

    edge = spread > model.edge_jump_m
    near_edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    dropped = edge & (rng.random((h, w)) < model.dropout_at_edges)
    holes = np.zeros((h, w), np.uint8)
    for _ in range(rng.integers(0, model.max_holes + 1)):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(2, 7)), int(rng.integers(2, 7)))
        cv2.ellipse(holes, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    weak = _weak_returns(fine, (w, h), rng, model, reflectance, glare)
    invalid = (area < 0.5) | dropped | holes.astype(bool) | (z > model.max_range_m) | (weak > 0.5)

    depth = np.where(invalid, 0.0, np.round(np.clip(noisy, 0, None) * 1000.0) / 1000.0).astype(np.float32)
    confidence = np.full((h, w), 2, np.uint8)
    confidence[near_edge | (spread > 0.005) | (z > 2.5) | (weak > 0.2)] = 1
    confidence[(spread > 0.05) | (depth == 0) | (z > 4.0)] = 0
    return depth, confidence


def _smooth_across_edges(z: np.ndarray, valid: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian smoothing of the valid depths, blind to edges (normalised convolution)."""
    weight = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma_px)
    blurred = cv2.GaussianBlur(np.where(valid, z, 0).astype(np.float32), (0, 0), sigma_px)
    return np.where(valid, blurred / np.maximum(weight, 1e-6), 0.0).astype(np.float32)


def _weak_returns(
    fine: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
    model: DepthNoise,
    reflectance: np.ndarray | None,
    glare: np.ndarray | None,
) -> np.ndarray:
    """Per depth pixel, how weak the LiDAR return is (0 fine … 1 lost), in blotches as on a phone."""
    w, h = size
    if reflectance is None or (model.dark_reflectance <= 0 and model.glare_dropout <= 0):
        return np.zeros((h, w), np.float32)
    seen = fine > 0
    dark = (
        np.clip(1.0 - reflectance / max(model.dark_reflectance, 1e-6), 0, 1) if model.dark_reflectance else 0
    )
    shiny = model.glare_dropout * np.clip((glare - 0.4) / 0.4, 0, 1) if glare is not None else 0
    p = np.where(seen, np.maximum(dark, shiny), 0).astype(np.float32)
    p = cv2.resize(p, (w, h), interpolation=cv2.INTER_AREA)
    field = cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), 1.5) * 3.0
    chance = 0.5 + 0.5 * np.tanh(field)  # about uniform on [0, 1], correlated over a few pixels
    return np.where(chance < p, 1.0, p * 0.5).astype(np.float32)


def rgb_sensor(rgb: np.ndarray, rng: np.random.Generator, noise: float = 1.5 / 255) -> np.ndarray:
    """Camera image (H, W, 3) uint8 from shaded colour in [0, 1], with a little sensor noise."""
    h, w = rgb.shape[:2]
    # Noise drawn at a quarter of the pixels and tiled with a random shift: as good under video
    # compression, and drawing 2M normals per frame was a fifth of the frame time.
    tile = rng.standard_normal((h // 2 + 1, w // 2 + 1, 3), dtype=np.float32)
    noise_image = np.tile(tile, (2, 2, 1))[:h, :w]
    noisy = rgb * 255.0 + np.float32(noise * 255.0) * noise_image + 0.5
    return np.clip(noisy, 0, 255).astype(np.uint8)
