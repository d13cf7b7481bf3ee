"""An RGB-D camera in the simulation: PyBullet's CPU renderer, then the synthetic generator's sensor model."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pybullet as pb

from spot_pipeline.geometry import camera_cv_to_gl, invert
from spot_pipeline.synth.sensor import DepthNoise, lidar_depth, rgb_sensor

NEAR_M, FAR_M = 0.05, 5.0


@dataclass
class CameraConfig:
    """LiDAR-like resolution and field of view, rendered finer so that edges get the sensor's mixed pixels."""

    width: int = 256
    height: int = 192
    fov_y_deg: float = 50.0
    supersample: int = 1  # 2 gives the sensor model finer edges, at twice the rendering time
    noise: DepthNoise = field(default_factory=DepthNoise)


@dataclass
class Frame:
    """One simulated frame at the working resolution."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = invalid
    segmentation: np.ndarray  # (H, W) int: the body seen at each pixel (-1: none)
    K: np.ndarray  # (3, 3)
    X_WC: np.ndarray  # (4, 4) OpenCV camera axes


def intrinsics(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """(3, 3) K of a centred pinhole with pixel centres at integer coordinates."""
    f = height / 2 / np.tan(np.radians(fov_y_deg) / 2)
    return np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])


class SimCamera:
    """A camera fixed in the world at X_WC."""

    def __init__(self, client: int, X_WC: np.ndarray, config: CameraConfig | None = None) -> None:
        self.client, self.X_WC, self.config = client, np.asarray(X_WC, float), config or CameraConfig()
        c = self.config
        self.K = intrinsics(c.width, c.height, c.fov_y_deg)
        self.fine_size = (c.width * c.supersample, c.height * c.supersample)
        view = invert(camera_cv_to_gl(self.X_WC))
        self.view = view.T.reshape(-1).tolist()  # column-major, as OpenGL
        self.projection = pb.computeProjectionMatrixFOV(c.fov_y_deg, c.width / c.height, NEAR_M, FAR_M)

    def render(self, rng: np.random.Generator) -> Frame:
        """Render the scene and pass it through the LiDAR and RGB noise models."""
        w, h = self.fine_size
        _, _, rgba, buffer, seg = pb.getCameraImage(
            w,
            h,
            self.view,
            self.projection,
            renderer=pb.ER_TINY_RENDERER,
            physicsClientId=self.client,
        )
        rgba = np.asarray(rgba, np.uint8).reshape(h, w, 4)
        buffer = np.asarray(buffer, np.float32).reshape(h, w)
        z = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * buffer)
        z[buffer >= 1.0] = 0.0
        size = (self.config.width, self.config.height)
        depth, _ = lidar_depth(z, size, rng, self.config.noise)
        colour = cv2.resize(rgba[..., :3], size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        seg = np.asarray(seg, np.int64).reshape(h, w)[:: self.config.supersample, :: self.config.supersample]
        return Frame(rgb_sensor(colour, rng), depth, seg, self.K.copy(), self.X_WC.copy())
