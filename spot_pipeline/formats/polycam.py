"""Polycam raw exports: keyframes/{images,cameras,depth,confidence} named by microsecond timestamp,
with corrected_images/ and corrected_cameras/ preferred when present."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline.errors import InputError
from spot_pipeline.formats.base import BadFrame, CaptureSource, RawFrame, check_image, check_pose, clean_depth
from spot_pipeline.geometry import camera_gl_to_cv

CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height") + tuple(
    f"t_{i}{j}" for i in range(3) for j in range(4)
)
# Polycam's confidence is 0 / 127 / 255 (low / medium / high); ours is 0 / 1 / 2.
CONFIDENCE_LEVELS = np.array([0, 127, 255])


class PolycamCapture(CaptureSource):
    """A Polycam raw export; camera JSON t_ij is row-major camera-to-world with ARKit camera axes."""

    format = "polycam"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        keyframes = self.path / "keyframes"
        corrected = (keyframes / "corrected_images").is_dir() and (keyframes / "corrected_cameras").is_dir()
        self.image_dir = keyframes / ("corrected_images" if corrected else "images")
        self.camera_dir = keyframes / ("corrected_cameras" if corrected else "cameras")
        self.depth_dir = keyframes / "depth"
        for folder in (self.image_dir, self.camera_dir, self.depth_dir):
            if not folder.is_dir():
                raise InputError(folder, "missing")
        stems = sorted((p.stem for p in self.camera_dir.glob("*.json")), key=_timestamp_key)
        if not stems:
            raise InputError(self.camera_dir, "no camera files")
        self.stems = stems
        self.cameras = [self._read_camera(self.camera_dir / f"{s}.json") for s in stems]
        self.timestamps = np.array([_timestamp_key(s) for s in stems], dtype=np.float64) / 1e6
        self.frame_ids = list(range(len(stems)))
        self.rgb_size = (int(self.cameras[0]["width"]), int(self.cameras[0]["height"]))
        steps = np.diff(self.timestamps)
        self.fps = float(1.0 / np.median(steps)) if len(steps) and np.median(steps) > 0 else 30.0
        first = cv2.imread(str(self.depth_dir / f"{stems[0]}.png"), cv2.IMREAD_UNCHANGED)
        if first is None or first.ndim != 2:
            raise InputError(self.depth_dir / f"{stems[0]}.png", "missing or unreadable depth image")
        self.depth_size = (first.shape[1], first.shape[0])

    @staticmethod
    def _read_camera(path: Path) -> dict:
        try:
            camera = json.loads(path.read_text())
        except (OSError, ValueError):
            raise InputError(path, "not valid JSON") from None
        missing = [k for k in CAMERA_KEYS if k not in camera]
        if missing:
            raise InputError(path, f"missing key(s) {', '.join(missing)}")
        return camera

    def frames(self) -> Iterator[RawFrame | BadFrame]:
        """Keyframes in timestamp order."""
        for i, (stem, camera) in enumerate(zip(self.stems, self.cameras, strict=True)):
            camera_path = self.camera_dir / f"{stem}.json"
            X_gl = np.eye(4)
            X_gl[:3, :4] = [[float(camera[f"t_{r}{c}"]) for c in range(4)] for r in range(3)]
            X_WC = camera_gl_to_cv(X_gl)
            image_path = self.image_dir / f"{stem}.jpg"
            image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
            size = (int(camera["width"]), int(camera["height"]))
            error = check_image(image, size, image_path, "RGB")
            if error is None and size != self.rgb_size:
                error = InputError(
                    camera_path, f"image size {size} differs from the first frame's {self.rgb_size}"
                )
            error = error or check_pose(X_WC, camera_path, i)
            depth_path = self.depth_dir / f"{stem}.png"
            depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
            error = error or check_image(depth, self.depth_size, depth_path, "depth")
            confidence = None
            conf_path = self.path / "keyframes" / "confidence" / f"{stem}.png"
            if error is None and conf_path.exists():
                raw = cv2.imread(str(conf_path), cv2.IMREAD_UNCHANGED)
                error = check_image(raw, self.depth_size, conf_path, "confidence")
                if error is None:
                    confidence = (
                        np.abs(raw[..., None].astype(np.int16) - CONFIDENCE_LEVELS)
                        .argmin(-1)
                        .astype(np.uint8)
                    )
            if error is not None:
                yield BadFrame(i, error)
                continue
            K = np.array([[camera["fx"], 0, camera["cx"]], [0, camera["fy"], camera["cy"]], [0, 0, 1]], float)
            yield RawFrame(
                i,
                float(self.timestamps[i]),
                image[:, :, ::-1].copy(),
                clean_depth(depth.astype(np.float32) / 1000.0),
                confidence,
                K,
                X_WC,
            )


def _timestamp_key(stem: str) -> float:
    try:
        return float(stem)
    except ValueError:
        return float("inf")
