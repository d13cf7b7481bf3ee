"""Rerun logging of a synthetic scene: meshes, camera path, true object trajectories, frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spot_pipeline import viz


def open_synth_recording(path: Path) -> viz.StageRecording:
    """A recording for the generator, rooted at /synth."""
    return viz.open_recording(path, "synth")


def log_frame(
    rec: viz.StageRecording,
    motion,
    i: int,
    K_rgb: np.ndarray,
    rgb: np.ndarray,
    depth: np.ndarray,
    instance: np.ndarray,
) -> None:
    """One frame: the camera with its image, sensor depth and ground-truth instance mask."""
    base = motion.capture_id
    rec.set_frame(i, float(motion.times[i]))
    h, w = rgb.shape[:2]
    viz.log_camera(rec, f"{base}/world/camera", K_rgb, w, h, motion.X_WC[i])
    viz.log_image(rec, f"{base}/world/camera/rgb", rgb[::2, ::2])
    viz.log_depth(rec, f"{base}/depth", depth)
    viz.log_mask(rec, f"{base}/mask", instance > 1, label=1)
    for model, X_WO in motion.objects.values():
        viz.log_pose(rec, f"{base}/world/{model.name}", X_WO[i])
    if motion.hand is not None:
        visible = bool(motion.hand_visible[i])
        viz.log_scalar(rec, f"{base}/hand_visible", float(visible))


def log_capture(rec: viz.StageRecording, motion) -> None:
    """Static content of a capture: object meshes, camera path and true object trajectories."""
    base = motion.capture_id
    for model, X_WO in motion.objects.values():
        mesh = model.mesh
        viz.log_mesh(
            rec,
            f"{base}/world/{model.name}/mesh",
            mesh.vertices,
            mesh.faces,
            np.asarray(mesh.visual.vertex_colors)[:, :3],
        )
        viz.log_trajectory(rec, f"{base}/world/trajectories/{model.name}", X_WO[:, :3, 3])
    viz.log_trajectory(rec, f"{base}/world/trajectories/camera", motion.X_WC[:, :3, 3])
    viz.log_pose(rec, f"{base}/world/table", motion.X_WTab, static=True)
