"""Stray Scanner folders: rgb.mp4, depth/*.png (mm), confidence/*.png, camera_matrix.csv, odometry.csv."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np

from spot_pipeline.geometry import pose_to_quat

ODOMETRY_HEADER = "timestamp, frame, x, y, z, qx, qy, qz, qw"
# The app records HEVC (H.265); PyAV's libx265 writes it and OpenCV's wheels decode it.
VIDEO_CODEC = "libx265"


class StrayWriter:
    """Streams frames into a Stray Scanner capture folder."""

    def __init__(
        self,
        path: Path,
        fps: float,
        rgb_size: tuple[int, int],
        depth_size: tuple[int, int],
        video_bits_per_pixel: float | None = None,
    ):
        self.path = Path(path)
        (self.path / "depth").mkdir(parents=True, exist_ok=True)
        (self.path / "confidence").mkdir(exist_ok=True)
        self.fps, self.rgb_size = fps, rgb_size
        self.container = av.open(str(self.path / "rgb.mp4"), "w")
        self.stream = self.container.add_stream(VIDEO_CODEC, rate=round(fps))
        self.stream.width, self.stream.height = rgb_size
        self.stream.pix_fmt = "yuv420p"
        if video_bits_per_pixel is None:
            self.stream.options = {"preset": "ultrafast", "crf": "23", "x265-params": "log-level=error"}
        else:  # constant bitrate, as the app's encoder: quality then drops with motion and detail
            kbps = max(int(video_bits_per_pixel * rgb_size[0] * rgb_size[1] * fps / 1000), 50)
            self.stream.options = {
                "preset": "fast",
                "x265-params": f"log-level=error:bitrate={kbps}:vbv-maxrate={kbps}:vbv-bufsize={kbps}",
            }
        self.odometry = open(self.path / "odometry.csv", "w")
        self.odometry.write(ODOMETRY_HEADER + "\n")
        self.K: np.ndarray | None = None

    def add_frame(self, index, timestamp, rgb, depth_m, confidence, K_rgb, X_WC) -> None:
        """Append a video frame, write depth and confidence PNGs, add an odometry row."""
        for packet in self.stream.encode(
            av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        ):
            self.container.mux(packet)
        depth_mm = np.round(depth_m * 1000.0).clip(0, 65535).astype(np.uint16)
        cv2.imwrite(str(self.path / "depth" / f"{index:06d}.png"), depth_mm)
        cv2.imwrite(str(self.path / "confidence" / f"{index:06d}.png"), confidence.astype(np.uint8))
        q, t = pose_to_quat(X_WC)
        values = [timestamp, index, *t, *q]
        self.odometry.write(
            ", ".join([f"{values[0]:.6f}", str(index)] + [f"{v:.9f}" for v in values[2:]]) + "\n"
        )
        self.K = np.asarray(K_rgb)

    def close(self) -> None:
        """Finish the video and write the camera matrix of the RGB video."""
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()
        self.odometry.close()
        if self.K is not None:
            np.savetxt(self.path / "camera_matrix.csv", self.K, delimiter=",", fmt="%.9f")
