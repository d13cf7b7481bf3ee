"""The camera for a clutter capture: a held phone's arc that hides the least of any object."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.camera import intrinsics, project
from spot_pipeline.geometry import invert, transform_points
from spot_pipeline.synth.camera_paths import handheld_path
from spot_pipeline.synth.generate import FOCAL_OVER_WIDTH
from spot_pipeline.synth.meshes import ObjectModel
from spot_pipeline.synth.render import Environment, FrameScene, MeshData

# Camera.
VIEW_SIZE = 160  # width of the small label images that choose the view
ARC_DEG = (25.0, 45.0)  # the phone sweeps this far around the table over the capture
ELEVATION_DEG = (38.0, 55.0)


def _arc_path(
    rng_seed, times: np.ndarray, X_WTab, centre_W, azimuth: float, distance: float, fps: float
) -> np.ndarray:
    """A held phone sweeping slowly around the table's vertical axis through centre_W."""
    rng = np.random.default_rng(rng_seed)
    elevation = np.radians(rng.uniform(*ELEVATION_DEG))
    sweep = np.radians(rng.uniform(*ARC_DEG)) * rng.choice([-1.0, 1.0])
    X_WC = handheld_path(rng, times, centre_W, X_WTab, distance, azimuth, elevation, fps)
    s = (times - times[0]) / max(times[-1] - times[0], 1e-9)
    turns = sweep * (3 * s**2 - 2 * s**3 - 0.5)  # eases in and out, like a person walking round
    up = X_WTab[:3, 2]
    out = X_WC.copy()
    for i, angle in enumerate(turns):
        R = Rotation.from_rotvec(up * angle).as_matrix()
        out[i, :3, :3] = R @ X_WC[i, :3, :3]
        out[i, :3, 3] = centre_W + R @ (X_WC[i, :3, 3] - centre_W)
    return out


def _view_K(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    f = FOCAL_OVER_WIDTH * w
    return intrinsics(f, f, (w - 1) / 2, (h - 1) / 2)


def _in_view(X_WC: np.ndarray, points_W: np.ndarray, size: tuple[int, int], margin: float = 0.04) -> bool:
    """Whether every point projects inside the image (with a margin) in every frame."""
    w, h = size
    K = _view_K(size)
    for X in X_WC:
        uv, z = project(K, transform_points(invert(X), points_W))
        inside = (uv[:, 0] > margin * w) & (uv[:, 0] < (1 - margin) * w)
        inside &= (uv[:, 1] > margin * h) & (uv[:, 1] < (1 - margin) * h)
        if np.any(z < 0.1) or not inside.all():
            return False
    return True


def _visibility(scenes, X_WCs: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Per object (columns) and frame (rows): the share of it that is not hidden by others."""
    full, alone = scenes
    K = _view_K(size)
    shares = []
    for X in X_WCs:
        labels = full.cast(K, *size, X, shade=False).instance
        row = []
        for inst, scene in alone.items():
            own = np.count_nonzero(scene.cast(K, *size, X, shade=False).instance == inst)
            row.append(np.count_nonzero(labels == inst) / max(own, 1))
        shares.append(row)
    return np.array(shares)


def choose_view(rng, times, X_WTab, objects: dict[int, tuple[ObjectModel, np.ndarray]], fps, rgb_size):
    """The camera path (N, 4, 4) whose views hide the least of any object, and that least share."""
    size = (VIEW_SIZE, max(round(VIEW_SIZE * rgb_size[1] / rgb_size[0]), 16))
    env = Environment(X_WTab, seed=0)  # geometry only: its textures do not matter here
    meshes = {inst: MeshData.from_trimesh(model.mesh) for inst, (model, _) in objects.items()}
    posed = [(inst, meshes[inst], X_WO) for inst, (_, X_WO) in objects.items()]
    scenes = (
        FrameScene(env, posed),
        {inst: FrameScene(env, [(inst, meshes[inst], X)]) for inst, _, X in posed},
    )
    points = np.vstack(
        [transform_points(X, model.mesh.convex_hull.vertices) for _, (model, X) in objects.items()]
    )
    footprint = transform_points(invert(X_WTab), points)[:, :2]
    middle = (footprint.min(axis=0) + footprint.max(axis=0)) / 2
    centre = transform_points(X_WTab, np.array([[*middle, 0.05]]))[0]  # a little above the table
    radius = float(np.linalg.norm(footprint - middle, axis=1).max())
    path_seed = int(rng.integers(1 << 62))
    base = rng.uniform(-np.pi, np.pi)
    checked = [0, len(times) // 2, len(times) - 1]
    best: tuple[float, np.ndarray] | None = None
    for azimuth in base + np.arange(12) * np.pi / 6:
        distance = max(0.55, 2.0 * radius)
        X_WC = _arc_path(path_seed, times, X_WTab, centre, azimuth, distance, fps)
        for _ in range(10):
            if _in_view(X_WC, points, size):
                break
            distance *= 1.1
            X_WC = _arc_path(path_seed, times, X_WTab, centre, azimuth, distance, fps)
        score = float(_visibility(scenes, X_WC[checked], size).min())
        if best is None or score > best[0]:
            best = (score, X_WC)
    return best[1], best[0]


def mask_box(mask: np.ndarray) -> list[int] | None:
    """[x0, y0, x1, y1] around a mask's pixels: pixel edges, so x1 − x0 is the width in pixels."""
    rows, cols = np.nonzero(mask)
    if not len(rows):
        return None
    return [int(cols.min()), int(rows.min()), int(cols.max()) + 1, int(rows.max()) + 1]
