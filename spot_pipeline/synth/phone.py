"""The phone's camera as a video app records it: auto exposure and white balance that drift and lag,
a rolling shutter and motion blur, noise that grows in the dark, soft optics, a tone curve.

The renderer hands this module linear radiance; nothing here knows about the scene.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from spot_pipeline.synth.trajectory import band_limited_noise

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)
MID_GREY = 0.18  # what auto exposure aims the scene's mean luminance at (linear)
SENSITIVITY = 20.0  # exposure = shutter × gain × this: indoor scenes land at gains (ISO/100) of 1–4


@dataclass
class PhoneCamera:
    """Parameters of the phone camera model (times in seconds, noise in linear signal units)."""

    shutter_s: tuple[float, float] = (1 / 120, 1 / 50)  # drawn per capture: indoor video exposure times
    readout_s: float = 0.022  # rolling shutter: the first row to the last (phone wide cameras: 20–30 ms)
    ae_time_constant_s: float = 0.35  # how fast auto exposure follows the scene
    ae_drift_ev: float = 0.15  # slow wander of the exposure (EV, one sigma)
    awb_time_constant_s: float = 0.8
    awb_drift: float = 0.03  # per-channel wander of the white balance (share, one sigma)
    awb_strength: float = 0.8  # how much of the light's colour the white balance takes out
    shot_noise: float = 0.0005  # variance per unit of linear signal, at gain 1
    read_noise: float = 0.0025  # standard deviation at gain 1
    vignetting: float = 0.25  # light lost in the image corners
    blur_px_at_640: float = 0.6  # optics and demosaicing (Gaussian sigma, pixels of a 640-wide image)
    video_bits_per_pixel: float = 0.1  # HEVC: about 8 Mbit/s at 1920×1440 and 30 fps, as the apps record


def exposure_windows(height: int, shutter_s: float, readout_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Sub-frame sample times (M,) around the frame time, and each row's weight per sample (M, H).

    Row r is exposed for `shutter_s` around its own readout time, (r / (H − 1) − ½) · readout_s from
    the frame's; a row averages the samples that fall in its window (motion blur), and rows see
    different samples (rolling shutter). The samples are half a shutter apart.
    """
    rows = np.linspace(-0.5, 0.5, height) * readout_s if height > 1 else np.zeros(1)
    span = readout_s + shutter_s
    count = int(np.ceil(span / (shutter_s / 2))) + 1
    count += 1 - count % 2  # odd, so that one sample is at the frame time itself
    times = np.linspace(-span / 2, span / 2, count)
    step = times[1] - times[0]
    lo = np.maximum(times[:, None] - step / 2, rows[None, :] - shutter_s / 2)
    hi = np.minimum(times[:, None] + step / 2, rows[None, :] + shutter_s / 2)
    weights = np.clip(hi - lo, 0, None)
    return times, weights / weights.sum(axis=0, keepdims=True)


def _lag(values: np.ndarray, fps: float, time_constant: float) -> np.ndarray:
    """First-order low-pass along the first axis, starting settled on the first value."""
    alpha = 1.0 - np.exp(-1.0 / (fps * time_constant))
    out = np.empty_like(values)
    out[0] = values[0]
    for i in range(1, len(values)):
        out[i] = out[i - 1] + alpha * (values[i] - out[i - 1])
    return out


@dataclass
class ExposurePlan:
    """Per frame: the exposure multiplier, the white-balance gains and the sensor gain."""

    exposure: np.ndarray  # (N,) linear radiance → linear sensor value
    white_balance: np.ndarray  # (N, 3)
    gain: np.ndarray  # (N,) analogue gain (ISO / 100): the noise grows with it
    shutter_s: float


def plan_exposure(
    meter_rgb: np.ndarray, fps: float, rng: np.random.Generator, camera: PhoneCamera
) -> ExposurePlan:
    """Auto exposure and auto white balance over a video, from each frame's mean radiance (N, 3)."""
    n = len(meter_rgb)
    meter = np.maximum(np.asarray(meter_rgb, np.float64), 1e-4)
    luminance = meter @ LUMINANCE.astype(np.float64)
    drift = band_limited_noise(rng, n, 4, sigma_frames=max(fps * 0.8, 1.0))
    ev = (
        _lag(np.log2(MID_GREY / luminance), fps, camera.ae_time_constant_s) + camera.ae_drift_ev * drift[:, 0]
    )
    exposure = 2.0**ev
    chroma = _lag(meter / luminance[:, None], fps, camera.awb_time_constant_s)  # the light's colour, seen
    white_balance = chroma ** (-camera.awb_strength) * (1 + camera.awb_drift * drift[:, 1:])
    white_balance /= white_balance @ LUMINANCE.astype(np.float64)[:, None]
    shutter = float(rng.uniform(*camera.shutter_s))
    gain = np.maximum(exposure / (shutter * SENSITIVITY), 0.5)
    return ExposurePlan(exposure, white_balance, gain, shutter)


@functools.lru_cache(maxsize=4)
def _vignette(height: int, width: int, strength: float) -> np.ndarray:
    """Light kept per pixel (H, W, 1): the same for every frame of a video, so made once."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2) / (
        ((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2
    )
    light = (1.0 - strength * r2)[:, :, None]
    light.flags.writeable = False  # shared by every caller through the cache
    return light


def camera_image(
    radiance: np.ndarray,
    exposure: float,
    white_balance: np.ndarray,
    gain: float,
    rng: np.random.Generator,
    camera: PhoneCamera,
) -> np.ndarray:
    """The video frame (H, W, 3) uint8 from linear radiance (H, W, 3) under one frame's exposure."""
    h, w = radiance.shape[:2]
    signal = (
        radiance
        * np.float32(exposure)
        * white_balance.astype(np.float32)
        * _vignette(h, w, camera.vignetting)
    )
    sigma = camera.blur_px_at_640 * w / 640
    signal = cv2.GaussianBlur(signal.astype(np.float32), (0, 0), sigma)
    std = np.sqrt(camera.shot_noise * gain * np.clip(signal, 0, None) + (camera.read_noise * gain) ** 2)
    noise = rng.standard_normal(signal.shape, dtype=np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 0.5) * 1.6  # demosaicing correlates neighbours' noise
    signal = signal + std.astype(np.float32) * noise
    # A soft shoulder before white, then the display gamma: highlights saturate, shadows lift.
    knee = 0.8
    shoulder = knee + (1 - knee) * np.tanh((signal - knee) / (1 - knee))
    toned = np.where(signal < knee, signal, shoulder)
    display = np.clip(toned, 0, 1) ** (1 / 2.2)
    return np.clip(display * 255.0 + 0.5, 0, 255).astype(np.uint8)


def blur_and_skew(
    radiance: np.ndarray,
    depth: np.ndarray,
    instance: np.ndarray,
    K: np.ndarray,
    motions: list[dict[int, np.ndarray]],
    weights: np.ndarray,
) -> np.ndarray:
    """Motion blur and rolling shutter (H, W, 3) from one rendered instant, by reprojection.

    `motions[m]` maps an instance id to the 4×4 that carries a point from the frame-time camera into
    the camera at sub-frame sample m (key -1: everything static); `weights` (M, H) are the rows'
    shares of each sample (`exposure_windows`). Each sample warps the image by the motion each pixel's
    surface makes (first order: disocclusions stretch), and rows blend their samples.
    """
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    points = rays * np.where(depth > 0, depth, 1e3)[..., None]  # (H, W, 3) frame-time camera
    out = np.zeros_like(radiance)
    for m, motion in enumerate(motions):
        rows = np.nonzero(weights[m] > 0)[0]
        if not len(rows):
            continue
        a, b = int(rows[0]), int(rows[-1]) + 1
        p = points[a:b]
        moved = p @ motion[-1][:3, :3].T.astype(np.float32) + motion[-1][:3, 3].astype(np.float32)
        ids = instance[a:b]
        for inst, X in motion.items():
            if inst < 0 or not np.any(sel := ids == inst):
                continue
            moved[sel] = p[sel] @ X[:3, :3].T.astype(np.float32) + X[:3, 3].astype(np.float32)
        z = np.maximum(moved[..., 2], 1e-3)
        du = K[0, 0] * moved[..., 0] / z + K[0, 2] - u[a:b]
        dv = K[1, 1] * moved[..., 1] / z + K[1, 2] - v[a:b]
        # Sample where this row's pixel was at the frame time: back along the displacement
        # (absolute coordinates in the whole image).
        map_x, map_y = (u[a:b] - du).astype(np.float32), (v[a:b] - dv).astype(np.float32)
        band = cv2.remap(radiance, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out[a:b] += weights[m, a:b, None, None].astype(np.float32) * band
    return out
