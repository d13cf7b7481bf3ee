"""Object poses in the loop: the project's own tracker on the simulated camera (`perception`), or the
simulator's poses with added noise (`oracle`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert, make_pose
from spot_pipeline.sim.camera import Frame
from spot_pipeline.sim.scene import Scene
from spot_pipeline.tracking.model import Observation, TrackedObject, nearest_depth
from spot_pipeline.tracking.register import RegisterConfig, register
from spot_pipeline.tracking.tracker import ObjectTracker, TrackConfig
from spot_pipeline.trajectory.canonical import turn_upright

ORACLE, PERCEPTION = "oracle", "perception"
WORLD_UP_Z = np.array([0.0, 0.0, 1.0])
MODES = (ORACLE, PERCEPTION)


@dataclass
class PerceptionConfig:
    """How poses are observed."""

    mode: str = ORACLE
    noise_m: float = 0.002  # oracle: σ of the position noise
    noise_deg: float = 1.0  # oracle: σ of the rotation noise
    # perception: frames per second rendered and tracked. The held source is predicted from the arm's
    # kinematics and the target stands still, so a slow camera loses little (the mug: 6 of 10 episodes
    # at 7.5 Hz, 5 of 10 at 15 Hz, in 2/3 of the time).
    camera_hz: float = 7.5


def _noisy(X: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    turn = Rotation.from_rotvec(rng.normal(0, np.radians(sigma_deg), 3)).as_matrix()
    return make_pose(turn @ X[:3, :3], X[:3, 3] + rng.normal(0, sigma_m, 3))


class Perception:
    """The latest estimate of the source and target world poses; `tick` is called every physics step."""

    def __init__(self, scene: Scene, config: PerceptionConfig, rng: np.random.Generator) -> None:
        self.scene, self.config, self.rng = scene, config, rng
        self.every = max(round(1.0 / (config.camera_hz * scene.dt)), 1)
        self.ticks = 0
        self.frame: Frame | None = None
        self.trackers: dict[str, ObjectTracker] = {}
        self.X_ES: np.ndarray | None = None  # the held source in the gripper frame, as last tracked
        if config.mode == PERCEPTION:
            self._register()

    def _register(self) -> None:
        """Register both objects in the first frame from the camera's segmentation (the stand-in for the
        segment stage's masks)."""
        scene = self.scene
        self.frame = frame = scene.camera.render(self.rng)
        bodies = {
            "source": (scene.source, scene.assets.source),
            "target": (scene.target, scene.assets.target),
        }
        config = RegisterConfig(subdivisions=1, in_plane=12, cells=32, refine_best=8)
        for role, (body, mesh) in bodies.items():
            symmetric = scene.assets.symmetry.source_z if role == "source" else scene.assets.symmetry.target_z
            obj = TrackedObject(role, mesh, symmetric_z=symmetric)
            mask = frame.segmentation == body
            found = register(Observation(frame.depth, frame.K, frame.rgb, mask), obj, config)
            X_WO = frame.X_WC @ found.X_CO if found is not None else getattr(scene, f"X_W{role[0].upper()}")()
            self.trackers[role] = ObjectTracker(obj, X_WO, TrackConfig(register=config))
        self.estimates = {role: t.history[-1] for role, t in self.trackers.items()}

    def tick(self) -> None:
        """After a physics step: render and track when a camera frame is due."""
        self.ticks += 1
        if self.config.mode != PERCEPTION or self.ticks % self.every:
            return
        self.frame = frame = self.scene.camera.render(self.rng)
        # The robot knows where its own arm is (its joints and model): its pixels are a known occluder.
        arm = frame.segmentation == self.scene.robot.body
        arm_depth = np.where(arm, frame.depth, 0.0).astype(np.float32)
        X_WE = self.scene.robot.X_WE()
        if self.X_ES is not None:
            # Held, the source moves with the hand: the arm's own kinematics predict it better than its
            # past velocity (refinement from there still sees a slip in the fingers), and a lost tracker
            # holds that prediction, so out of sight the hand says where it is.
            self.trackers["source"].history = [X_WE @ self.X_ES]
        size = (frame.depth.shape[1], frame.depth.shape[0])
        source = self.trackers["source"]
        # As in the track stage, each object knows what hides it: the target (first) the source where it
        # is about to be, the source the target's fresh render.
        X_CS = invert(frame.X_WC) @ source.history[-1]
        hides = {"target": source.obj.render_in_image(frame.K, X_CS, size)}
        for role in ("target", "source"):
            tracker = self.trackers[role]
            occluder = nearest_depth(arm_depth, hides[role])
            obs = Observation(frame.depth, frame.K, frame.rgb, occluder=occluder if occluder.any() else None)
            step = tracker.step(obs, frame.X_WC)
            hides["source"] = step.rendered if role == "target" else None
            if role == "source" and self.X_ES is not None and step.confidence >= tracker.config.recover:
                self.X_ES = invert(X_WE) @ step.X_WO
            self.estimates[role] = step.X_WO

    def grasped(self, held: bool) -> None:
        """The gripper closed on the source (or let it go): from now its pose predicts the source's."""
        if held and self.config.mode == PERCEPTION:
            self.X_ES = invert(self.scene.robot.X_WE()) @ self.estimates["source"]
        else:
            self.X_ES = None

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(X_WS, X_WT) as the robot believes them now."""
        if self.config.mode == PERCEPTION:
            # A flat target fits its depth upside down as well as upright; gravity says which it is, as in
            # the canonicalize stage.
            bounds = self.scene.assets.target.bounds
            X_WT, _ = turn_upright(self.estimates["target"][None], (bounds[0, 2], bounds[1, 2]), WORLD_UP_Z)
            return self.estimates["source"], X_WT[0]
        c = self.config
        return (
            _noisy(self.scene.X_WS(), self.rng, c.noise_m, c.noise_deg),
            _noisy(self.scene.X_WT(), self.rng, c.noise_m, c.noise_deg),
        )
