"""The canonical capture: aligned RGB, metric depth and confidence in chunks, with cameras.

Layout of an ingest artifact:
  capture.json       sizes, format, frame count, dropped frames
  cameras.npz        per frame: timestamp, source frame number, K (working resolution),
                     K_rgb and K_depth (the capture's own resolutions), X_WC (OpenCV axes)
  frames/NNNNN.npz   chunks of `chunk_frames` frames: rgb (C, H, W, 3) uint8,
                     depth (C, H, W) float32 metres (0 = invalid), confidence (C, H, W) uint8
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CAPTURE_FILE = "capture.json"
CAMERAS_FILE = "cameras.npz"
FRAMES_DIR = "frames"


@dataclass
class Frame:
    """One canonical frame: RGB and depth registered at the working resolution."""

    index: int  # position in the canonical capture
    source_index: int  # the capture's own frame number
    timestamp: float
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    confidence: np.ndarray  # (H, W) uint8 in {0, 1, 2}
    K: np.ndarray  # (3, 3) at the working resolution
    X_WC: np.ndarray  # (4, 4) camera-to-world, OpenCV camera axes


class CaptureWriter:
    """Appends frames to a canonical capture, holding at most one chunk in memory."""

    def __init__(self, root: Path, chunk_frames: int = 32) -> None:
        self.root = Path(root)
        (self.root / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
        self.chunk_frames = chunk_frames
        self._chunk: list[Frame] = []
        self._chunks = 0
        self.cameras: dict[str, list] = {
            k: [] for k in ("timestamp", "source_index", "K", "K_rgb", "K_depth", "X_WC")
        }

    def __len__(self) -> int:
        return len(self.cameras["timestamp"])

    def add(self, frame: Frame, K_rgb: np.ndarray, K_depth: np.ndarray) -> None:
        """Add the next frame (its index must equal the number written so far)."""
        assert frame.index == len(self), "frames are added in order"
        for key, value in (
            ("timestamp", frame.timestamp),
            ("source_index", frame.source_index),
            ("K", frame.K),
            ("K_rgb", K_rgb),
            ("K_depth", K_depth),
            ("X_WC", frame.X_WC),
        ):
            self.cameras[key].append(value)
        self._chunk.append(frame)
        if len(self._chunk) == self.chunk_frames:
            self._flush()

    def _flush(self) -> None:
        if not self._chunk:
            return
        np.savez_compressed(
            self.root / FRAMES_DIR / f"{self._chunks:05d}.npz",
            rgb=np.stack([f.rgb for f in self._chunk]),
            depth=np.stack([f.depth for f in self._chunk]).astype(np.float32),
            confidence=np.stack([f.confidence for f in self._chunk]).astype(np.uint8),
        )
        self._chunks += 1
        self._chunk = []

    def close(self, meta: dict) -> None:
        """Write the last chunk, the cameras and capture.json."""
        self._flush()
        arrays = {k: np.asarray(v) for k, v in self.cameras.items()}
        np.savez(self.root / CAMERAS_FILE, **arrays)
        meta = {**meta, "frames": len(self), "chunk_frames": self.chunk_frames, "chunks": self._chunks}
        (self.root / CAPTURE_FILE).write_text(json.dumps(meta, indent=2))


class Capture:
    """Reads a canonical capture by frame index, decoding one chunk at a time."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.meta = json.loads((self.root / CAPTURE_FILE).read_text())
        with np.load(self.root / CAMERAS_FILE) as cameras:
            self.timestamps = cameras["timestamp"]  # (N,)
            self.source_index = cameras["source_index"]  # (N,)
            self.K = cameras["K"]  # (N, 3, 3)
            self.K_rgb = cameras["K_rgb"]  # (N, 3, 3)
            self.K_depth = cameras["K_depth"]  # (N, 3, 3)
            self.X_WC = cameras["X_WC"]  # (N, 4, 4)
        self.size = tuple(self.meta["size"])  # working (W, H)
        self._chunk_frames = int(self.meta["chunk_frames"])
        self._cached: tuple[int, dict[str, np.ndarray]] | None = None

    def __len__(self) -> int:
        return len(self.timestamps)

    def _chunk(self, c: int) -> dict[str, np.ndarray]:
        if self._cached is None or self._cached[0] != c:
            with np.load(self.root / FRAMES_DIR / f"{c:05d}.npz") as data:
                self._cached = (c, {k: data[k] for k in ("rgb", "depth", "confidence")})
        return self._cached[1]

    def frame(self, i: int) -> Frame:
        """Frame i (0-based)."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} of a {len(self)}-frame capture")
        chunk = self._chunk(i // self._chunk_frames)
        j = i % self._chunk_frames
        return Frame(
            i,
            int(self.source_index[i]),
            float(self.timestamps[i]),
            chunk["rgb"][j],
            chunk["depth"][j],
            chunk["confidence"][j],
            self.K[i],
            self.X_WC[i],
        )

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[Frame]:
        """Frames start, start + step, … before stop, streamed chunk by chunk."""
        for i in range(start, len(self) if stop is None else min(stop, len(self)), step):
            yield self.frame(i)
