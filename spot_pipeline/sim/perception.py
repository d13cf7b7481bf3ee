"""Object poses in the loop: the project's own tracker on the simulated camera (`perception`), or the
simulator's poses with added noise (`oracle`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import invert, make_pose, rotation_distance
from spot_pipeline.sim.camera import Frame
from spot_pipeline.sim.scene import Scene
from spot_pipeline.tracking.config import TrackConfig, for_role
from spot_pipeline.tracking.model import Observation, TrackedObject, nearest_depth
from spot_pipeline.tracking.register import RegisterConfig, register, standing_rotations, viewpoint_rotations
from spot_pipeline.tracking.tracker import TRACKED, ObjectTracker
from spot_pipeline.trajectory.canonical import average_pose, turn_upright

ORACLE, PERCEPTION = "oracle", "perception"
WORLD_UP_Z = np.array([0.0, 0.0, 1.0])
MODES = (ORACLE, PERCEPTION)
STANDING_TURNS = 72  # 5° apart
# A tracked pose is trusted to say where a still object is when this much of it is in view: a mug under
# the pouring kettle, a quarter seen, slid 12 cm along the kettle at a confidence of 0.7–0.8.
TRUSTED_VISIBLE = 0.5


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
    target_moved_m: float = 0.01  # a target observed this far from its average has moved: start afresh
    target_moved_deg: float = 5.0


def _noisy(X: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    turn = Rotation.from_rotvec(rng.normal(0, np.radians(sigma_deg), 3)).as_matrix()
    return make_pose(turn @ X[:3, :3], X[:3, 3] + rng.normal(0, sigma_m, 3))


def pose_error(X_a: np.ndarray, X_b: np.ndarray, symmetric_z: bool = False) -> tuple[float, float]:
    """(m, degrees) between two poses; for an object symmetric about its z axis, only that axis counts."""
    if symmetric_z:
        angle = np.arccos(np.clip(X_a[:3, 2] @ X_b[:3, 2], -1.0, 1.0))
    else:
        angle = rotation_distance(X_a[:3, :3], X_b[:3, :3])
    return float(np.linalg.norm(X_a[:3, 3] - X_b[:3, 3])), float(np.degrees(angle))


class StaticPose:
    """A pose averaged over its observations since it last moved, as the canonicalize stage averages a
    static target: the target frame's noise, which a lever arm multiplies, averages out. A move is
    believed once `persist` observations in a row lie off the average (1: at once, as a moved target is
    followed; 2 for a grasp, which one stray observation would otherwise shift), or at once where one
    lies `jump` times as far off (a slip, larger than any error of the tracker's)."""

    def __init__(self, moved_m: float, moved_deg: float, persist: int = 1, jump: float = np.inf) -> None:
        self.moved_m, self.moved_deg, self.persist, self.jump = moved_m, moved_deg, persist, jump
        self.seen: list[np.ndarray] = []
        self.off: list[np.ndarray] = []  # the observations off the average since the last one on it
        self.mean: np.ndarray | None = None

    def update(self, X: np.ndarray, trusted: bool = True) -> np.ndarray:
        """Add an observation (4, 4); returns the average. An untrusted one (the object mostly hidden,
        where a refinement may slide) neither moves nor restarts it."""
        if self.mean is not None and not trusted:
            return self.mean
        if self.mean is not None:
            m, deg = pose_error(X, self.mean)
            if m > self.moved_m or deg > self.moved_deg:
                self.off.append(X)
                far = m > self.jump * self.moved_m or deg > self.jump * self.moved_deg
                if len(self.off) < self.persist and not far:
                    return self.mean
                self.seen, X = ([] if far else self.off[:-1]), self.off[-1]
            self.off = []
        self.seen.append(X)
        self.mean = average_pose(np.stack(self.seen))
        return self.mean


class Perception:
    """The latest estimate of the source and target world poses; `tick` is called every physics step."""

    def __init__(self, scene: Scene, config: PerceptionConfig, rng: np.random.Generator) -> None:
        self.scene, self.config, self.rng = scene, config, rng
        self.every = max(round(1.0 / (config.camera_hz * scene.dt)), 1)
        self.ticks = 0
        self.frame: Frame | None = None
        self.trackers: dict[str, ObjectTracker] = {}
        self.X_ES: np.ndarray | None = None  # the held source in the gripper frame, as last tracked
        self.target = StaticPose(config.target_moved_m, config.target_moved_deg)  # the target believed
        self.last: tuple[np.ndarray, np.ndarray] | None = None  # what `poses` last answered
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
        grid = viewpoint_rotations(config.subdivisions, config.in_plane)
        ups = {"source": scene.assets.up_S, "target": scene.assets.up_T}
        for role, (body, mesh) in bodies.items():
            symmetric = scene.assets.symmetry.source_z if role == "source" else scene.assets.symmetry.target_z
            obj = TrackedObject(role, mesh, symmetric_z=symmetric)
            mask = frame.segmentation == body
            # The objects stand on the table as they stood in the demos, and the robot knows where up is:
            # the standing poses at fine turns join the grid (a kettle's spout is a small part of its
            # view, and the grid's nearest turn may lie 25° from it).
            standing = standing_rotations(frame.X_WC[:3, :3].T, ups[role], WORLD_UP_Z, STANDING_TURNS)
            rotations = np.concatenate([grid, standing])
            found = register(
                Observation(frame.depth, frame.K, frame.rgb, mask), obj, config, rotations=rotations
            )
            X_WO = frame.X_WC @ found.X_CO if found is not None else getattr(scene, f"X_W{role[0].upper()}")()
            self.trackers[role] = ObjectTracker(obj, X_WO, for_role(TrackConfig(register=config), obj, role))
        self.estimates = {role: t.history[-1] for role, t in self.trackers.items()}
        self.confidences: dict[str, float] = {}  # the latest step's, per role (none before the first)
        self.target.update(self._upright(self.estimates["target"]))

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
            self.confidences[role] = step.confidence
        trusted = self.trusted("target")
        believed = self.target.update(self._upright(self.estimates["target"]), trusted)
        if not trusted:
            # Mostly hidden, the target's refinement may slide along what hides it: the next frame starts
            # from where the target is believed to stand, not from where it slid.
            self.trackers["target"].history = [believed]

    def trusted(self, role: str) -> bool:
        """Whether the latest estimate of an object was tracked with at least half of it in view (always,
        for the oracle)."""
        if self.config.mode != PERCEPTION:
            return True
        tracker = self.trackers[role]
        return (
            tracker.status == TRACKED
            and self.confidences.get(role, 1.0) >= tracker.config.recover
            and tracker.reported_visible >= TRUSTED_VISIBLE
        )

    def grasped(self, held: bool) -> None:
        """The gripper closed on the source (or let it go): from now its pose predicts the source's."""
        if held and self.config.mode == PERCEPTION:
            self.X_ES = invert(self.scene.robot.X_WE()) @ self.estimates["source"]
        else:
            self.X_ES = None

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(X_WS, X_WT) as the robot believes them now: the target averaged since it last moved."""
        if self.config.mode == PERCEPTION:
            self.last = self.estimates["source"], self.target.mean
        else:
            # Each call is an observation: it draws noise and joins the target's average (a recording
            # reads `last` instead, or it would change the episode it records).
            c = self.config
            X_WS = _noisy(self.scene.X_WS(), self.rng, c.noise_m, c.noise_deg)
            self.last = X_WS, self.target.update(_noisy(self.scene.X_WT(), self.rng, c.noise_m, c.noise_deg))
        return self.last

    def _upright(self, X_WT: np.ndarray) -> np.ndarray:
        """A flat target fits its depth upside down as well as upright; gravity says which it is, as in
        the canonicalize stage."""
        bounds = self.scene.assets.target.bounds
        X, _ = turn_upright(X_WT[None], (bounds[0, 2], bounds[1, 2]), WORLD_UP_Z)
        return X[0]
