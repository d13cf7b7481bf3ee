"""Plain folders from any RGB-D sensor: rgb/, depth/ (uint16 × depth_scale), optional confidence/,
intrinsics.json, optional poses.txt (16 numbers a line, row-major X_WC, OpenCV axes)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline.errors import InputError
from spot_pipeline.formats.base import BadFrame, CaptureSource, RawFrame, check_image, check_pose, clean_depth

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class FolderCapture(CaptureSource):
    """A plain RGB-D folder; without poses.txt the camera is static (X_WC = I)."""

    format = "folder"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        info_path = self.path / "intrinsics.json"
        try:
            info = json.loads(info_path.read_text())
        except (OSError, ValueError):
            raise InputError(info_path, "missing or not valid JSON") from None
        for key in ("K", "width", "height"):
            if key not in info:
                raise InputError(info_path, f"missing key {key!r}")
        self.K = np.asarray(info["K"], dtype=np.float64)
        if self.K.shape != (3, 3) or not np.all(np.isfinite(self.K)):
            raise InputError(info_path, "K must be a 3x3 matrix")
        self.rgb_size = (int(info["width"]), int(info["height"]))
        self.depth_scale = float(info.get("depth_scale", 0.001))
        self.fps = float(info.get("fps", 30.0))
        self.rgb_files = sorted(
            p for p in (self.path / "rgb").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
        )
        if not self.rgb_files:
            raise InputError(self.path / "rgb", "no images")
        depth_dir = self.path / "depth"
        if not depth_dir.is_dir():
            raise InputError(depth_dir, "missing depth folder")
        self.depth_files = [depth_dir / f"{p.stem}.png" for p in self.rgb_files]
        missing = [p for p in self.depth_files if not p.is_file()]
        if missing:
            raise InputError(missing[0], f"missing ({len(missing)} of {len(self.rgb_files)} depth images)")
        n = len(self.rgb_files)
        self.frame_ids = list(range(n))
        self.timestamps = np.arange(n) / self.fps
        poses_path = self.path / "poses.txt"
        if poses_path.is_file():
            try:
                values = np.loadtxt(poses_path, ndmin=2)
            except ValueError:
                raise InputError(poses_path, "cannot parse; expected 16 numbers per line") from None
            if values.shape != (n, 16):
                raise InputError(
                    poses_path, f"expected {n} lines of 16 numbers, got {values.shape[0]}x{values.shape[1]}"
                )
            self.poses = values.reshape(n, 4, 4)
        else:
            self.poses = np.tile(np.eye(4), (n, 1, 1))
            self.has_poses = False
        first = cv2.imread(str(self.depth_files[0]), cv2.IMREAD_UNCHANGED)
        if first is None or first.ndim != 2:
            raise InputError(self.depth_files[0], "cannot read a single-channel depth image")
        self.depth_size = (first.shape[1], first.shape[0])

    def frames(self) -> Iterator[RawFrame | BadFrame]:
        """Frames in file-name order."""
        for i, (rgb_path, depth_path) in enumerate(zip(self.rgb_files, self.depth_files, strict=True)):
            image = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
            error = check_image(image, self.rgb_size, rgb_path, "RGB")
            depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
            error = error or check_image(depth, self.depth_size, depth_path, "depth")
            error = error or check_pose(self.poses[i], self.path / "poses.txt", i)
            confidence = None
            conf_path = self.path / "confidence" / f"{rgb_path.stem}.png"
            if error is None and conf_path.exists():
                confidence = cv2.imread(str(conf_path), cv2.IMREAD_UNCHANGED)
                error = check_image(confidence, self.depth_size, conf_path, "confidence")
            if error is not None:
                yield BadFrame(i, error)
                continue
            yield RawFrame(
                i,
                float(self.timestamps[i]),
                image[:, :, ::-1].copy(),
                clean_depth(depth.astype(np.float32) * self.depth_scale),
                confidence,
                self.K,
                self.poses[i],
            )
