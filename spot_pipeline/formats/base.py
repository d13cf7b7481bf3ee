"""What every capture reader yields: frames with RGB, metric depth, confidence, K and X_WC."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spot_pipeline.errors import InputError
from spot_pipeline.geometry import is_rigid, pose_from_quat


@dataclass
class RawFrame:
    """One frame as the capture holds it (RGB and depth at their own resolutions)."""

    index: int  # the capture's own frame number
    timestamp: float  # seconds
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (h, w) float32 metres, 0 = invalid
    confidence: np.ndarray | None  # (h, w) uint8 in {0, 1, 2}, None when the sensor has none
    K_rgb: np.ndarray  # (3, 3) intrinsics of the RGB image
    X_WC: np.ndarray  # (4, 4) camera-to-world, OpenCV camera axes


@dataclass
class BadFrame:
    """A frame that cannot be used, and why (the file and the problem)."""

    index: int
    error: InputError


class CaptureSource:
    """Base of the format readers: metadata up front, frames streamed in order."""

    format: str = ""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.rgb_size: tuple[int, int] = (0, 0)  # (W, H)
        self.depth_size: tuple[int, int] = (0, 0)
        self.fps: float = 30.0
        self.frame_ids: list[int] = []
        self.has_poses = True  # False: the poses are placeholders (identity) to be estimated

    def __len__(self) -> int:
        return len(self.frame_ids)

    def frames(self) -> Iterator[RawFrame | BadFrame]:
        """Every frame in order; a frame that fails its checks comes as a BadFrame."""
        raise NotImplementedError

    def close(self) -> None:
        """Release open files."""


def check_pose(X: np.ndarray, where: Path, frame: int) -> InputError | None:
    """An error for a pose that is not finite or not rigid, else None."""
    if not np.all(np.isfinite(X)):
        return InputError(where, f"frame {frame}: pose has NaN or infinite values")
    if not is_rigid(X, atol=1e-3):
        return InputError(where, f"frame {frame}: pose is not a rigid transform")
    return None


def poses_from_quaternions(q_xyzw: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4, 4) from stored quaternions and translations, and which quaternions were bad
    (not finite or not unit: a non-rigid pose); those frames get I, to be reported per frame."""
    q = np.array(q_xyzw, dtype=np.float64)
    bad = ~np.isfinite(q).all(axis=1) | (np.abs(np.linalg.norm(q, axis=1) - 1) > 1e-3)
    q[bad] = [0, 0, 0, 1]
    return pose_from_quat(q, t), bad


def check_image(image: np.ndarray | None, size: tuple[int, int], where: Path, what: str) -> InputError | None:
    """An error for an unreadable image or one of the wrong size (size is (W, H))."""
    if image is None:
        return InputError(where, f"cannot read the {what} image")
    if image.shape[1] != size[0] or image.shape[0] != size[1]:
        return InputError(
            where, f"{what} image is {image.shape[1]}x{image.shape[0]}, expected {size[0]}x{size[1]}"
        )
    return None


def check_timestamps(timestamps: np.ndarray, where: Path) -> None:
    """Raise unless timestamps are finite and strictly increasing."""
    if not np.all(np.isfinite(timestamps)):
        raise InputError(where, "timestamps contain NaN or infinite values")
    steps = np.diff(timestamps)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise InputError(
            where,
            f"timestamps are not increasing at row {i + 1} "
            f"({timestamps[i]:.6f} after {timestamps[i - 1]:.6f})",
        )


def clean_depth(depth: np.ndarray) -> np.ndarray:
    """Depth as float32 metres with NaN, infinite and negative values marked invalid (0)."""
    depth = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
