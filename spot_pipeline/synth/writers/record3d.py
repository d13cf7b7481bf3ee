"""Record3D `.r3d` files: a zip of `metadata` JSON and rgbd/<i>.jpg, .depth, .conf (LZFSE)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import lzfse
import numpy as np

from spot_pipeline.geometry import camera_cv_to_gl, pose_to_quat


class Record3DWriter:
    """Streams frames into a Record3D capture: ARKit/OpenGL camera axes, column-major K."""

    def __init__(
        self,
        path: Path,
        fps: float,
        rgb_size: tuple[int, int],
        depth_size: tuple[int, int],
        video_bits_per_pixel: float | None = None,
    ):
        self.path = Path(path)
        # Record3D stores JPEGs; at a phone's video bitrate the quality setting is about 75.
        self.jpeg_quality = 90 if video_bits_per_pixel is None else 75
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.zip = zipfile.ZipFile(self.path, "w", compression=zipfile.ZIP_STORED)
        self.fps, self.rgb_size, self.depth_size = fps, rgb_size, depth_size
        self.poses: list[list[float]] = []
        self.timestamps: list[float] = []
        self.intrinsics: list[list[float]] = []
        self.K: np.ndarray | None = None

    def add_frame(self, index, timestamp, rgb, depth_m, confidence, K_rgb, X_WC) -> None:
        """Write the JPEG, the LZFSE depth (float32 m) and confidence (uint8) of one frame."""
        ok, jpg = cv2.imencode(
            ".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        )
        assert ok
        self.zip.writestr(f"rgbd/{index}.jpg", jpg.tobytes())
        self.zip.writestr(f"rgbd/{index}.depth", lzfse.compress(depth_m.astype("<f4").tobytes()))
        self.zip.writestr(f"rgbd/{index}.conf", lzfse.compress(confidence.astype(np.uint8).tobytes()))
        q, t = pose_to_quat(camera_cv_to_gl(X_WC))
        self.poses.append([*q.tolist(), *t.tolist()])
        self.timestamps.append(float(timestamp))
        self.intrinsics.append(
            [float(K_rgb[0, 0]), float(K_rgb[1, 1]), float(K_rgb[0, 2]), float(K_rgb[1, 2])]
        )
        self.K = np.asarray(K_rgb, dtype=np.float64)

    def close(self) -> None:
        """Write the metadata and close the zip."""
        w, h = self.rgb_size
        dw, dh = self.depth_size
        metadata = {
            "w": w,
            "h": h,
            "dw": dw,
            "dh": dh,
            "fps": self.fps,
            "K": self.K.T.reshape(-1).tolist() if self.K is not None else [],  # column-major
            "poses": self.poses,
            "initPose": self.poses[0] if self.poses else [0, 0, 0, 1, 0, 0, 0],
            "frameTimestamps": self.timestamps,
            "perFrameIntrinsicCoeffs": self.intrinsics,
            "cameraType": 1,
        }
        self.zip.writestr("metadata", json.dumps(metadata))
        self.zip.close()
