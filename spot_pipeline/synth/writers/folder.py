"""Plain RGB-D folders: rgb/%06d.png, depth/%06d.png (uint16 mm), confidence/, intrinsics.json, poses.txt."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

DEPTH_SCALE = 0.001  # metres per depth unit: millimetres


class FolderWriter:
    """Streams frames into the plain-folder format (for sensors other than the iPhone apps)."""

    def __init__(self, path: Path, fps: float, rgb_size: tuple[int, int], depth_size: tuple[int, int]):
        self.path = Path(path)
        for sub in ("rgb", "depth", "confidence"):
            (self.path / sub).mkdir(parents=True, exist_ok=True)
        self.fps, self.rgb_size = fps, rgb_size
        self.poses = open(self.path / "poses.txt", "w")
        self.K: np.ndarray | None = None

    def add_frame(self, index, timestamp, rgb, depth_m, confidence, K_rgb, X_WC) -> None:
        """Write the PNGs of one frame and its pose line."""
        cv2.imwrite(str(self.path / "rgb" / f"{index:06d}.png"), np.ascontiguousarray(rgb[:, :, ::-1]))
        depth = np.round(np.asarray(depth_m) / DEPTH_SCALE).clip(0, 65535).astype(np.uint16)
        cv2.imwrite(str(self.path / "depth" / f"{index:06d}.png"), depth)
        if confidence is not None:
            cv2.imwrite(str(self.path / "confidence" / f"{index:06d}.png"), confidence.astype(np.uint8))
        self.poses.write(" ".join(f"{v:.9f}" for v in np.asarray(X_WC).reshape(16)) + "\n")
        self.K = np.asarray(K_rgb)

    def close(self) -> None:
        """Write intrinsics.json."""
        self.poses.close()
        w, h = self.rgb_size
        K = self.K.tolist() if self.K is not None else None
        info = {"K": K, "width": w, "height": h, "depth_scale": DEPTH_SCALE, "fps": self.fps}
        (self.path / "intrinsics.json").write_text(json.dumps(info, indent=2))
