"""Stray Scanner folders: rgb.mp4, depth/ (mm PNG or older .npy), confidence/, camera_matrix.csv,
odometry.csv (9 columns, or more with per-frame intrinsics), optional imu.csv."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import cv2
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

POSE_COLUMNS = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")
INTRINSIC_COLUMNS = ("fx", "fy", "cx", "cy")


def read_camera_matrix(path: Path) -> np.ndarray:
    """The 3×3 K of the RGB video from camera_matrix.csv."""
    try:
        K = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError):
        raise InputError(path, "cannot parse a 3x3 camera matrix") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(
            path, f"expected a 3x3 camera matrix with positive focal lengths, got shape {K.shape}"
        )
    return K


def read_odometry(path: Path) -> dict[str, np.ndarray]:
    """Columns of odometry.csv by name (header spaces stripped); checks required columns."""
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f, skipinitialspace=True) if r]
    if not rows:
        raise InputError(path, "empty file")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"header lacks column(s) {', '.join(missing)} (header: {', '.join(header)})")
    try:
        # Newer app versions leave optional columns (the distortion centre) empty when unknown.
        table = np.array([[float(v) if v.strip() else np.nan for v in r] for r in rows[1:]], dtype=np.float64)
    except ValueError:
        raise InputError(path, "non-numeric value in the table") from None
    if table.ndim != 2 or len(table) == 0 or table.shape[1] != len(header):
        raise InputError(path, f"expected rows of {len(header)} values under the header")
    return {name: table[:, i] for i, name in enumerate(header)}


class StrayCapture(CaptureSource):
    """A Stray Scanner capture folder."""

    format = "stray"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        for name in ("rgb.mp4", "camera_matrix.csv", "odometry.csv"):
            if not (self.path / name).is_file():
                raise InputError(self.path / name, "missing")
        if not (self.path / "depth").is_dir():
            raise InputError(self.path / "depth", "missing depth folder")
        self.K = read_camera_matrix(self.path / "camera_matrix.csv")
        odometry = read_odometry(self.path / "odometry.csv")
        self._odometry_path = self.path / "odometry.csv"
        ids = odometry["frame"]
        if np.any(ids != np.round(ids)) or np.any(np.diff(ids) <= 0):
            raise InputError(self._odometry_path, "frame numbers must be increasing integers")
        check_timestamps(odometry["timestamp"], self._odometry_path)
        self.frame_ids = [int(i) for i in ids]
        self.timestamps = odometry["timestamp"]
        self.poses, self._bad_quaternion = poses_from_quaternions(
            np.stack([odometry[c] for c in ("qx", "qy", "qz", "qw")], axis=1),
            np.stack([odometry[c] for c in ("x", "y", "z")], axis=1),
        )
        self.per_frame_K = None
        if all(c in odometry for c in INTRINSIC_COLUMNS):
            self.per_frame_K = np.tile(np.eye(3), (len(ids), 1, 1))
            self.per_frame_K[:, 0, 0], self.per_frame_K[:, 1, 1] = odometry["fx"], odometry["fy"]
            self.per_frame_K[:, 0, 2], self.per_frame_K[:, 1, 2] = odometry["cx"], odometry["cy"]

        self._video_path = self.path / "rgb.mp4"
        video = cv2.VideoCapture(str(self._video_path))
        if not video.isOpened():
            raise InputError(self._video_path, "cannot open the video (unreadable or not a video)")
        self.rgb_size = (int(video.get(cv2.CAP_PROP_FRAME_WIDTH)), int(video.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        fps = video.get(cv2.CAP_PROP_FPS)
        video.release()
        if self.rgb_size[0] <= 0 or self.rgb_size[1] <= 0:
            raise InputError(self._video_path, "the video reports no frame size")
        steps = np.diff(self.timestamps)
        self.fps = float(1.0 / np.median(steps)) if len(steps) else float(fps or 30.0)
        first = self._read_depth(self.frame_ids[0])
        if first is None:
            raise InputError(self._depth_path(self.frame_ids[0]), "missing or unreadable depth image")
        self.depth_size = (first.shape[1], first.shape[0])
        self.imu = self._read_imu()

    def _depth_path(self, frame: int) -> Path:
        png = self.path / "depth" / f"{frame:06d}.png"
        return (
            png
            if png.exists() or not (self.path / "depth" / f"{frame:06d}.npy").exists()
            else self.path / "depth" / f"{frame:06d}.npy"
        )

    def _read_depth(self, frame: int) -> np.ndarray | None:
        path = self._depth_path(frame)
        if not path.is_file():
            return None
        if path.suffix == ".npy":
            try:
                depth = np.load(path)
            except (OSError, ValueError):
                return None
        else:
            depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.ndim != 2:
            return None
        # Millimetres in uint16 (PNG and the older .npy); a float array is taken as metres.
        return clean_depth(depth / 1000.0 if np.issubdtype(depth.dtype, np.integer) else depth)

    def _read_imu(self) -> np.ndarray | None:
        path = self.path / "imu.csv"
        if not path.is_file():
            return None
        try:
            table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except ValueError:
            raise InputError(path, "cannot parse the IMU table") from None
        return table

    def frames(self) -> Iterator[RawFrame | BadFrame]:
        """Decode the video once, keeping the frames that odometry lists (by frame number)."""
        video = cv2.VideoCapture(str(self._video_path))
        position = -1
        try:
            for k, frame_id in enumerate(self.frame_ids):
                image = None
                while position < frame_id:
                    ok, image = video.read()
                    if not ok:
                        raise InputError(
                            self._video_path,
                            f"truncated: the video ends after {position + 1} "
                            f"frames but odometry lists frame {frame_id}",
                        )
                    position += 1
                error = check_image(image, self.rgb_size, self._video_path, "RGB")
                if error is None and self._bad_quaternion[k]:
                    error = InputError(
                        self._odometry_path, f"frame {frame_id}: quaternion is not finite or not unit"
                    )
                error = error or check_pose(self.poses[k], self._odometry_path, frame_id)
                depth = self._read_depth(frame_id)
                if error is None:
                    error = check_image(depth, self.depth_size, self._depth_path(frame_id), "depth")
                confidence = None
                conf_path = self.path / "confidence" / f"{frame_id:06d}.png"
                if error is None and conf_path.exists():
                    confidence = cv2.imread(str(conf_path), cv2.IMREAD_UNCHANGED)
                    error = check_image(confidence, self.depth_size, conf_path, "confidence")
                if error is not None:
                    yield BadFrame(frame_id, error)
                    continue
                K = self.K if self.per_frame_K is None else self.per_frame_K[k]
                yield RawFrame(
                    frame_id,
                    float(self.timestamps[k]),
                    image[:, :, ::-1].copy(),
                    depth,
                    confidence,
                    K,
                    self.poses[k],
                )
        finally:
            video.release()
