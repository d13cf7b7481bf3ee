"""Record3D `.r3d` files: a zip of `metadata` (JSON) and rgbd/<i>.jpg (or rgbd.mp4),
rgbd/<i>.depth (LZFSE float32 metres) and rgbd/<i>.conf (LZFSE uint8)."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import lzfse
import numpy as np

from spot_pipeline.errors import InputError
from spot_pipeline.formats.base import (
    BadFrame,
    CaptureSource,
    RawFrame,
    check_image,
    check_pose,
    check_timestamps,
    clean_depth,
    poses_from_quaternions,
)
from spot_pipeline.geometry import camera_gl_to_cv

REQUIRED_KEYS = ("w", "h", "dw", "dh", "K", "poses")


class Record3DCapture(CaptureSource):
    """A Record3D export; poses are ARKit camera-to-world with OpenGL camera axes."""

    format = "record3d"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        try:
            self.zip = zipfile.ZipFile(self.path)
            names = set(self.zip.namelist())
        except (zipfile.BadZipFile, OSError):
            raise InputError(self.path, "not a valid .r3d file (a corrupt or truncated zip)") from None
        where = Path(f"{self.path}:metadata")
        if "metadata" not in names:
            raise InputError(where, "missing")
        try:
            meta = json.loads(self.zip.read("metadata"))
        except (ValueError, zipfile.BadZipFile):
            raise InputError(where, "not valid JSON") from None
        missing = [k for k in REQUIRED_KEYS if k not in meta]
        if missing:
            raise InputError(where, f"missing key(s) {', '.join(missing)}")
        self.meta = meta
        self.names = names
        self.rgb_size = (int(meta["w"]), int(meta["h"]))
        self.depth_size = (int(meta["dw"]), int(meta["dh"]))
        K = np.asarray(meta["K"], dtype=np.float64)
        if K.size != 9 or not np.all(np.isfinite(K)):
            raise InputError(where, "K must hold 9 numbers (column-major 3x3)")
        self.K = K.reshape(3, 3).T  # stored column-major
        poses = np.asarray(meta["poses"], dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 7 or len(poses) == 0:
            raise InputError(where, "poses must be a list of [qx, qy, qz, qw, tx, ty, tz]")
        X_WC_gl, self._bad_quaternion = poses_from_quaternions(poses[:, :4], poses[:, 4:])
        self.poses = camera_gl_to_cv(X_WC_gl)
        n = len(poses)
        self.fps = float(meta.get("fps") or 30.0)
        timestamps = np.asarray(meta.get("frameTimestamps") or np.arange(n) / self.fps, dtype=np.float64)
        if len(timestamps) != n:
            raise InputError(where, f"{len(timestamps)} frameTimestamps for {n} poses")
        check_timestamps(timestamps, where)
        self.timestamps = timestamps
        coeffs = meta.get("perFrameIntrinsicCoeffs")
        self.per_frame_K = None
        if coeffs:
            coeffs = np.asarray(coeffs, dtype=np.float64)
            if coeffs.shape != (n, 4):
                raise InputError(where, f"perFrameIntrinsicCoeffs must be {n} rows of [fx, fy, cx, cy]")
            self.per_frame_K = np.tile(np.eye(3), (n, 1, 1))
            self.per_frame_K[:, 0, 0], self.per_frame_K[:, 1, 1] = coeffs[:, 0], coeffs[:, 1]
            self.per_frame_K[:, 0, 2], self.per_frame_K[:, 1, 2] = coeffs[:, 2], coeffs[:, 3]
        self.video = "rgbd.mp4" in names and "rgbd/0.jpg" not in names
        for i in range(n):
            if f"rgbd/{i}.depth" not in names:
                raise InputError(Path(f"{self.path}:rgbd/{i}.depth"), f"missing ({n} poses listed)")
            if not self.video and f"rgbd/{i}.jpg" not in names:
                raise InputError(Path(f"{self.path}:rgbd/{i}.jpg"), f"missing ({n} poses listed)")
        self.frame_ids = list(range(n))

    def _member(self, name: str) -> Path:
        return Path(f"{self.path}:{name}")

    def _decompress(self, name: str, dtype, size: int) -> np.ndarray | None:
        try:
            data = np.frombuffer(lzfse.decompress(self.zip.read(name)), dtype=dtype)
        except Exception:  # lzfse raises its own error type on corrupt data
            return None
        if data.size != size:
            return None
        w, h = self.depth_size
        return data.reshape(h, w)

    def _rgb_frames(self) -> Iterator[np.ndarray | None]:
        if not self.video:
            for i in self.frame_ids:
                buffer = np.frombuffer(self.zip.read(f"rgbd/{i}.jpg"), np.uint8)
                yield cv2.imdecode(buffer, cv2.IMREAD_COLOR)
            return
        # OpenCV reads video from a path, so the (small) mp4 member is extracted to a temp file.
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            video_path = self.zip.extract("rgbd.mp4", tmp)
            video = cv2.VideoCapture(video_path)
            for i in self.frame_ids:
                ok, image = video.read()
                if not ok:
                    raise InputError(
                        self._member("rgbd.mp4"), f"truncated: ends after {i} of {len(self)} frames"
                    )
                yield image
            video.release()

    def frames(self) -> Iterator[RawFrame | BadFrame]:
        """Frames in order: image, depth and confidence from the zip, pose from the metadata."""
        w, h = self.depth_size
        for i, image in zip(self.frame_ids, self._rgb_frames(), strict=True):
            rgb_name = "rgbd.mp4" if self.video else f"rgbd/{i}.jpg"
            error = check_image(image, self.rgb_size, self._member(rgb_name), "RGB")
            if error is None and self._bad_quaternion[i]:
                error = InputError(
                    self._member("metadata"), f"frame {i}: quaternion is not finite or not unit"
                )
            error = error or check_pose(self.poses[i], self._member("metadata"), i)
            depth = self._decompress(f"rgbd/{i}.depth", "<f4", w * h)
            if error is None and depth is None:
                error = InputError(self._member(f"rgbd/{i}.depth"), f"cannot decode {w}x{h} float32 depth")
            confidence = None
            if error is None and f"rgbd/{i}.conf" in self.names:
                confidence = self._decompress(f"rgbd/{i}.conf", np.uint8, w * h)
                if confidence is None:
                    error = InputError(self._member(f"rgbd/{i}.conf"), f"cannot decode {w}x{h} confidence")
            if error is not None:
                yield BadFrame(i, error)
                continue
            K = self.K if self.per_frame_K is None else self.per_frame_K[i]
            yield RawFrame(
                i,
                float(self.timestamps[i]),
                image[:, :, ::-1].copy(),
                clean_depth(depth),
                None if confidence is None else confidence.copy(),
                K,
                self.poses[i],
            )

    def close(self) -> None:
        """Close the zip."""
        self.zip.close()
