"""Writers of synthetic captures in the real apps' formats, one module per format."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np


class CaptureWriter(Protocol):
    """Receives frames one at a time (streamed, never held) and finishes the capture on close."""

    path: Path

    def add_frame(
        self,
        index: int,
        timestamp: float,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        confidence: np.ndarray,
        K_rgb: np.ndarray,
        X_WC: np.ndarray,
    ) -> None:
        """Write one frame: RGB (H, W, 3) uint8, depth (h, w) metres, confidence 0/1/2,
        K of the RGB image, camera-to-world pose with OpenCV axes as the phone reports it."""
        ...

    def close(self) -> None:
        """Finish the files (video trailer, metadata)."""
        ...


def make_writer(
    fmt: str,
    path: Path,
    fps: float,
    rgb_size: tuple[int, int],
    depth_size: tuple[int, int],
    video_bits_per_pixel: float | None = None,
) -> CaptureWriter:
    """A writer for `stray` (Stray Scanner folder), `r3d` (Record3D file) or `folder` (plain).

    `video_bits_per_pixel`: compress the RGB as the app does at its bitrate (HEVC for Stray, JPEG
    quality for Record3D); None keeps the easy case's near-lossless settings. Plain folders are PNG.
    """
    if fmt == "stray":
        from spot_pipeline.synth.writers.stray import StrayWriter

        return StrayWriter(path, fps, rgb_size, depth_size, video_bits_per_pixel)
    if fmt == "r3d":
        from spot_pipeline.synth.writers.record3d import Record3DWriter

        return Record3DWriter(path, fps, rgb_size, depth_size, video_bits_per_pixel)
    if fmt == "folder":
        from spot_pipeline.synth.writers.folder import FolderWriter

        return FolderWriter(path, fps, rgb_size, depth_size)
    raise ValueError(f"unknown capture format {fmt!r}")
