"""Per-episode Rerun recordings: robot, objects (true and tracked), predicted trajectories, camera."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as pb
import rerun as rr
import trimesh

from spot_pipeline import viz
from spot_pipeline.sim.episode import Episode


class EpisodeRecorder:
    """Logs an episode at the control rate; the camera image every `image_every`-th logged frame."""

    def __init__(self, path: Path, root: str, image_every: int = 5) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = viz.open_recording(path, root)
        self.rec.log("", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.image_every, self.frames, self.predictions_logged = image_every, 0, 0

    def start(self, episode: Episode) -> None:
        """The objects' surfaces once, as points in their bodies' frames (a mesh per episode would make
        hundreds of recordings heavy)."""
        for role in ("source", "target"):
            mesh = getattr(episode.scene.assets, role)
            points, _ = trimesh.sample.sample_surface_even(mesh, 1500, seed=0)
            viz.log_points(self.rec, f"world/{role}/true/surface", points, radius=0.002, static=True)

    def __call__(self, episode: Episode) -> None:
        scene, rec = episode.scene, self.rec
        rec.set_frame(self.frames, scene.time)
        viz.log_pose(rec, "world/source/true", scene.X_WS())
        viz.log_pose(rec, "world/target/true", scene.X_WT())
        links = pb.getLinkStates(scene.robot.body, list(range(12)), physicsClientId=scene.client)
        base = pb.getBasePositionAndOrientation(scene.robot.body, physicsClientId=scene.client)[0]
        viz.log_trajectory(rec, "world/robot/arm", np.array([base, *[s[4] for s in links]]), static=False)
        viz.log_pose(rec, "world/robot/gripper", scene.robot.X_WE())
        perception = getattr(episode, "perception", None)
        if perception is not None and perception.last is not None:
            X_WS, X_WT = perception.last
            viz.log_points(rec, "world/source/estimated", X_WS[None, :3, 3], radius=0.006)
            viz.log_points(rec, "world/target/estimated", X_WT[None, :3, 3], radius=0.006)
            error = np.linalg.norm(X_WS[:3, 3] - scene.X_WS()[:3, 3])
            viz.log_scalar(rec, "tracking/source_error_m", float(error))
            if perception.frame is not None and self.frames % self.image_every == 0:
                viz.log_image(rec, "camera/rgb", perception.frame.rgb)
        predictions = episode.result.predictions
        if len(predictions) > self.predictions_logged:
            X_WT = scene.X_WT()
            future = predictions[-1]  # (H, 4, 4) source in target
            points = np.einsum("ij,hjk->hik", X_WT, future)[:, :3, 3]
            viz.log_trajectory(rec, "world/predicted", points, static=False)
            self.predictions_logged = len(predictions)
        self.frames += 1

    def finish(self, episode: Episode) -> None:
        """The outcome as text; close the file."""
        r = episode.result
        verdict = "success" if r.success else f"failure: {r.failure}"
        viz.log_text(self.rec, "outcome", f"{verdict} after {r.steps} steps ({r.note})".strip())
        self.rec.close()
