"""One closed-loop episode: grasp, then observe → X_TS → predict → execute K keyframes → repeat, until
the end state fires; release, settle, judge."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from spot_pipeline.geometry import invert, make_pose, pose_to_quat, transform_points
from spot_pipeline.policy.policy import Policy
from spot_pipeline.sim import grasp as grasping
from spot_pipeline.sim import perturb
from spot_pipeline.sim import push as pushing
from spot_pipeline.sim.bodies import inertial_pose, set_body_pose
from spot_pipeline.sim.checks import Outcome, TaskCheck
from spot_pipeline.sim.perception import Perception, PerceptionConfig, StaticPose, pose_error
from spot_pipeline.sim.robot import GRASP_LINK
from spot_pipeline.sim.scene import Scene

POLICY, REPLAY = "policy", "replay"
NONE, SLIP, MOVE_TARGET = "none", "slip", "move-target"
PERTURBATIONS = (NONE, SLIP, MOVE_TARGET)
TRACKING, PLACING, CONSTRAINT, GRASP = "tracking", "placing", "task-constraint", "grasp"


@dataclass
class EpisodeConfig:
    """What runs the episode and what goes wrong on purpose."""

    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    perturbation: str = NONE
    perturb_at_step: int = 2  # after this many executed keyframes
    slip_deg: float = 15.0
    slip_m: float = 0.01
    target_shift_m: float = 0.03
    max_steps: int = 25
    # Camera frames watched, the scene still, before the grasp is chosen: the source's observations are
    # averaged, as the target's always are (one noisy draw tilted a plate's rim into its riser).
    watch_frames: int = 5
    # X_SE is measured afresh when two observations in a row put the grasp this far from its average
    # (past the tracker's error on a held object: up to 1.5 cm and 9° at times), or one twice as far
    # (a slip: 1 cm and 15°)
    regrasp_m: float = 0.01
    regrasp_deg: float = 6.0
    measure_lift_m: float = 0.02  # the grasp X_SE is measured with the source lifted this far
    tracking_error_m: float = 0.02  # an estimate off by more than this while acting is a tracking failure
    tracking_error_deg: float = 15.0
    pregrasp_m: float = 0.08
    transit_m: float = 0.15  # the hand comes down to the pregrasp pose from this far above it
    grasp_limits: tuple[int, ...] = (300, 1500)  # the best-ranked grasps searched, then more of them
    retreat_m: float = 0.1
    settle_s: float = 1.0
    weld: bool = False  # debugging only: weld the source to the hand instead of holding it by friction
    push: pushing.PushConfig | None = field(default_factory=pushing.PushConfig)  # None: never push
    seed: int = 0


@dataclass
class EpisodeResult:
    """What happened, for the table and the recordings."""

    outcome: Outcome | None
    success: bool
    failure: str | None  # tracking | placing | task-constraint | grasp
    steps: int
    end_fired: bool
    sim_seconds: float
    grasp_width: float = 0.0
    true_X_TS: list = field(default_factory=list)  # (4, 4) per control tick while held or pushed
    estimated_X_TS: list = field(default_factory=list)
    predictions: list = field(default_factory=list)  # (H, 4, 4) source-in-target per policy step
    max_tracking_error_m: float = 0.0
    max_tracking_error_deg: float = 0.0
    slipped: tuple[float, float] = (0.0, 0.0)  # the slip reached (degrees, metres)
    pushes: int = 0  # pushes the rest of the way, after the hand could follow the source no further
    note: str = ""


class Episode:
    """Runs one episode in a scene; `controller` is a Policy or, for the replay baseline, None."""

    def __init__(self, scene: Scene, check: TaskCheck, policy: Policy | None, config: EpisodeConfig) -> None:
        self.scene, self.check, self.policy, self.config = scene, check, policy, config
        self.rng = np.random.default_rng(config.seed)
        self.result = EpisodeResult(None, False, None, 0, False, 0.0)
        self.held = False
        self.pushing = False  # the source let go and pushed the rest of the way
        self.grasp: grasping.Grasp | None = None
        self.log_every = max(round(1 / (15.0 * scene.dt)), 1)
        self.ticks = 0
        self.on_frame = None  # optional hook (ticks) for recordings
        self.X_ES_grasped: np.ndarray | None = None  # true source-in-hand pose after closing, and at release
        self.X_ES_released: np.ndarray | None = None
        self.weld: int | None = None

    # --- the world advancing ---------------------------------------------------------------------

    def step(self) -> None:
        self.scene.step()
        self.perception.tick()
        self.ticks += 1
        if self.ticks % self.log_every == 0:
            if self.held or self.pushing:
                X_WS_est, X_WT_est = (
                    self.perception.poses() if self.config.perception.mode == "perception" else (None, None)
                )
                self.result.true_X_TS.append(self.scene.X_TS())
                if X_WS_est is not None:
                    self.result.estimated_X_TS.append(invert(X_WT_est) @ X_WS_est)
            if self.on_frame is not None:
                self.on_frame(self)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Believed (X_WS, X_WT), with the tracking error against the truth kept."""
        X_WS, X_WT = self.perception.poses()
        symmetry = self.scene.assets.symmetry
        pairs = ((X_WS, self.scene.X_WS(), symmetry.source_z), (X_WT, self.scene.X_WT(), symmetry.target_z))
        for est, true, symmetric in pairs:
            m, deg = pose_error(est, true, symmetric)
            self.result.max_tracking_error_m = max(self.result.max_tracking_error_m, m)
            self.result.max_tracking_error_deg = max(self.result.max_tracking_error_deg, deg)
        return X_WS, X_WT

    # --- phases ----------------------------------------------------------------------------------

    def _choose(
        self,
        X_WS: np.ndarray,
        X_WT: np.ndarray,
        grasps: list[grasping.Grasp],
        carry: tuple[bool, ...] = (True, False),
        limits: tuple[int, ...] | None = None,
    ) -> grasping.Grasp | None:
        """The grasp for the source at X_WS and the target at X_WT, or None where the arm reaches none.
        `carry` says, in turn, whether the grasp must also let the arm carry the source along the nearest
        demo (True) or only pick it up (False); `limits`, how many of the best-ranked are searched."""
        scene, robot = self.scene, self.scene.robot
        path_X_TS = scene.assets.nearest_path(invert(X_WT) @ X_WS, scene.riser_m)

        def reachable(X_WE: np.ndarray, along_path: bool) -> bool:
            pregrasp = X_WE @ make_pose(t=[0, 0, -self.config.pregrasp_m])
            poses = [make_pose(t=[0, 0, self.config.transit_m]) @ pregrasp, pregrasp, X_WE]
            if along_path:  # the hand must also reach the nearest demo's keyframes after its start, in turn
                X_SE = invert(X_WS) @ X_WE
                poses += [X_WT @ X_TS @ X_SE for X_TS in path_X_TS[1:]]
            return robot.reaches(np.stack(poses), avoid=(scene.target,))

        # A grasp the arm can carry through the demonstrated motion (a kettle's pour asks the wrist to turn
        # far), or, where none can, one it can at least pick up with; further down the ranking only where
        # the arm reaches none of the best.
        paths = scene.assets.keyframe_paths(scene.riser_m, invert(X_WT) @ X_WS)
        for limit in limits or self.config.grasp_limits:
            for along_path in carry:
                chosen = grasping.choose(
                    grasps,
                    X_WS,
                    0.0,
                    scene.assets.source,
                    scene.assets.target_surface,
                    paths,
                    feasible=lambda X_WE, along=along_path: reachable(X_WE, along),
                    limit=limit,
                    obstacle_W=scene.riser_W,
                )
                if chosen is not None:
                    return chosen
        return None

    def _watch(self) -> tuple[np.ndarray, np.ndarray]:
        """(X_WS, X_WT) believed after watching the still scene for `watch_frames` camera frames."""
        still = StaticPose(np.inf, np.inf)
        X_WS, X_WT = self.observe()
        X_WS = still.update(X_WS)
        for _ in range(self.config.watch_frames - 1):
            self.scene.settle(self.perception.every * self.scene.dt, self.step)
            X_WS_seen, X_WT = self.observe()
            X_WS = still.update(X_WS_seen)
        return X_WS, X_WT

    def _place_robot(self, grasps: list[grasping.Grasp]) -> None:
        """Set the robot up on the side of the table from which it can carry the source along the
        demonstrated motion, as a person would place it, or else pick it up: the side the scene chose
        first, then the other. The episode then chooses its grasp from what it observes."""
        X_WS, X_WT, first = self.scene.X_WS(), self.scene.X_WT(), self.config.grasp_limits[:1]
        for carry in (True, False):
            for _ in range(2):
                if self._choose(X_WS, X_WT, grasps, carry=(carry,), limits=first) is not None:
                    return
                self.scene.switch_sides()

    def _grasp(
        self, X_WS: np.ndarray, X_WT: np.ndarray, grasps: list[grasping.Grasp]
    ) -> grasping.Grasp | None:
        scene, robot = self.scene, self.scene.robot
        chosen = self._choose(X_WS, X_WT, grasps)
        if chosen is None:
            return None
        X_WE = X_WS @ chosen.X_SE
        pregrasp = X_WE @ make_pose(t=[0, 0, -self.config.pregrasp_m])
        # Down to the pregrasp from above it: a straight line from where the hand waits may cross the
        # source (a rim taken from the far side: the arm swept the plate off its riser).
        robot.move_to(make_pose(t=[0, 0, self.config.transit_m]) @ pregrasp, self.step, scene.dt)
        robot.move_to(pregrasp, self.step, scene.dt)
        robot.move_to(X_WE, self.step, scene.dt)
        robot.grip(True, self.step, scene.dt)
        self.held = True
        self.perception.grasped(True)
        if self.config.weld:
            # PyBullet's constraint frames are in the base's inertial frame, not the mesh's.
            X_EI = invert(robot.X_WE()) @ scene.X_WS() @ inertial_pose(scene.client, scene.source)
            q, t = pose_to_quat(invert(X_EI))
            self.weld = pb.createConstraint(
                robot.body,
                GRASP_LINK,
                scene.source,
                -1,
                pb.JOINT_FIXED,
                [0, 0, 0],
                [0, 0, 0],
                t.tolist(),
                childFrameOrientation=q.tolist(),
                physicsClientId=scene.client,
            )
        self.X_ES_grasped = invert(robot.X_WE()) @ scene.X_WS()
        return chosen

    def _perturb(self) -> None:
        scene, c = self.scene, self.config
        if c.perturbation == "slip":
            self.result.slipped = perturb.slip(scene, self.step, c.slip_deg, c.slip_m)
        elif c.perturbation == "move-target":
            angle = self.rng.uniform(0, 2 * np.pi)
            shift = make_pose(t=[c.target_shift_m * np.cos(angle), c.target_shift_m * np.sin(angle), 0])
            set_body_pose(scene.client, scene.target, shift @ scene.X_WT())

    def run(self, grasps: list[grasping.Grasp], replay_X_TS: np.ndarray | None = None) -> EpisodeResult:
        """Grasp, act, release, settle and judge. replay_X_TS (K, 4, 4): the replay baseline's keyframes."""
        scene, c, result = self.scene, self.config, self.result
        scene.settle(0.3)
        self._place_robot(grasps)
        self.perception = Perception(scene, c.perception, self.rng)
        start_X_TS = scene.X_TS()
        X_WS, X_WT = self._watch()
        chosen = self._grasp(X_WS, X_WT, grasps)
        if chosen is None:
            return self._finish(start_X_TS, GRASP, "no reachable grasp clears the table and the target")
        result.grasp_width, self.grasp = chosen.width, chosen
        X_WS, X_WT = self.observe()
        X_WT_fixed = X_WT
        history = [invert(X_WT) @ X_WS]
        if c.measure_lift_m > 0:  # the object settles in the fingers once its weight hangs on them
            scene.robot.move_to(
                make_pose(t=[0, 0, c.measure_lift_m]) @ scene.robot.X_WE(), self.step, scene.dt
            )
            X_WS, X_WT = self.observe()
        # The grasp X_SE is averaged over every observation while it holds; a slip moves it for good.
        grip = StaticPose(c.regrasp_m, c.regrasp_deg, persist=2, jump=2.0)
        X_SE = grip.update(invert(X_WS) @ scene.robot.X_WE())
        done = False
        plan = list(replay_X_TS[1:]) if replay_X_TS is not None else None
        for step in range(c.max_steps):
            if step == c.perturb_at_step and c.perturbation != "none":
                first = len(result.true_X_TS)
                self._perturb()
                self.X_ES_grasped = invert(scene.robot.X_WE()) @ scene.X_WS()  # a slip is no drop
            X_WS, X_WT = self.observe()
            if plan is None:
                if not self.pushing:
                    # The grasp as the tracker now sees it: a slip shows as a lasting change of X_SE.
                    X_SE = grip.update(invert(X_WS) @ scene.robot.X_WE())
                    # The held source is where the hand holds it (the arm knows its own pose): an
                    # observation's noise is averaged into X_SE rather than jolting the pose seen.
                    X_WS = scene.robot.X_WE() @ invert(X_SE)
                X_TS = invert(X_WT) @ X_WS
                if step:
                    history.append(X_TS)
                future, p_end = self.policy.predict(
                    np.stack(history[:1] + history[-8:]), scene.assets.description, seed=c.seed + step
                )
                result.predictions.append(future)
                if step and p_end > self.policy.config.end_threshold:  # judged once it has acted
                    done = True
                    break
                if self.pushing or self._hand_blocked(future[0], X_SE):
                    if self._push(X_WS, X_WT, future[-1]):
                        result.steps += 1
                        continue
                    if self.pushing:  # let go, and nothing left to push
                        break
                goals, X_WT_goal = future[: self.policy.config.execute], X_WT
            else:
                if not plan:
                    done = True
                    break
                goals, X_WT_goal = [plan.pop(0)], X_WT_fixed  # open loop: the world as first seen
            for X_TS_goal in goals:
                scene.robot.move_to(
                    X_WT_goal @ X_TS_goal @ X_SE, self.step, scene.dt, settle_s=0.1, pressed=scene.target_push
                )
            result.steps += 1
            if step == c.perturb_at_step and c.perturbation != "none":
                # The perturbation and the move that answers it are not judged against the constraints:
                # the frames after it are, so what is left uncorrected (an open-loop replay) still counts.
                result.true_X_TS = result.true_X_TS[:first]
        result.end_fired = done
        if not self.pushing:
            self._release()
        scene.robot.move_to(scene.robot.X_WE() @ make_pose(t=[0, 0, -c.retreat_m]), self.step, scene.dt)
        scene.settle(c.settle_s, self.step)
        failure = None
        if c.perception.mode == "perception" and (
            result.max_tracking_error_m > c.tracking_error_m
            or result.max_tracking_error_deg > c.tracking_error_deg
        ):
            failure = TRACKING
        return self._finish(start_X_TS, failure)

    def _release(self) -> None:
        scene = self.scene
        self.X_ES_released = invert(scene.robot.X_WE()) @ scene.X_WS()
        if self.weld is not None:
            pb.removeConstraint(self.weld, physicsClientId=scene.client)
            self.weld = None
        scene.robot.grip(False, self.step, scene.dt, seconds=0.4)
        self.held = False
        self.perception.grasped(False)

    def _hand_blocked(self, X_TS_goal: np.ndarray, X_SE: np.ndarray) -> bool:
        """Whether the hand, holding the source at X_SE, would touch the target with the source at
        X_TS_goal; asked only where the chosen grasp does not clear the demos all the way."""
        if self.config.push is None or self.policy is None or self.grasp is None or self.grasp.clear >= 1.0:
            return False
        return grasping.hand_hits(X_TS_goal @ X_SE, self.grasp.width, self.scene.assets.target_surface)

    def _push(self, X_WS: np.ndarray, X_WT: np.ndarray, X_TS_goal: np.ndarray) -> bool:
        """Let go (the first time, where the target will hold the source up) and push the source level
        towards X_TS_goal; False where what is left of the motion is not a push, the arm reaches no way
        to push it, or the pushes are used up."""
        scene, robot, c = self.scene, self.scene.robot, self.config.push
        X_WS_goal = X_WT @ X_TS_goal
        shift = pushing.planar_rest(X_WS, X_WS_goal, c)
        if shift is None or self.result.pushes >= c.pushes:
            return False
        source, X_TS = scene.assets.source, invert(X_WT) @ X_WS
        if not self.pushing and not pushing.supported(
            transform_points(X_TS, source.vertices),
            transform_points(X_TS, grasping.mass_centre(source)[None])[0],
            X_WT[:3, :3].T @ shift,
            scene.assets.target_surface.points,
            scene.assets.up_T,
            c,
        ):
            return False
        vertices_W = transform_points(X_WS, source.vertices)
        turn = pushing.push_turn(robot, scene.target, vertices_W, shift, c)
        if turn is None:
            return False
        if not self.pushing:
            self._release()
            self.pushing = True
            robot.move_to(robot.X_WE() @ make_pose(t=[0, 0, -self.config.pregrasp_m]), self.step, scene.dt)
            X_WS, _ = self.observe()  # let go, it settled: the push starts from where it lies now
            shift = pushing.planar_rest(X_WS, X_WS_goal, c)
            if shift is None:
                return False
            vertices_W = transform_points(X_WS, source.vertices)
        above, start, end = pushing.push_poses(vertices_W, shift, c, *turn)
        robot.move_to(make_pose(t=[0, 0, c.clear_m]) @ robot.X_WE(), self.step, scene.dt)
        robot.move_to(above, self.step, scene.dt)
        robot.grip(True, self.step, scene.dt, seconds=0.3)
        for X_WE in (start, end, start):
            robot.move_to(X_WE, self.step, scene.dt)
        self.result.pushes += 1
        return True

    def _finish(self, start_X_TS: np.ndarray, failure: str | None, note: str = "") -> EpisodeResult:
        result = self.result
        held = np.array(result.true_X_TS) if result.true_X_TS else np.zeros((0, 4, 4))
        outcome = self.check.judge(held, self.scene.X_TS(), start_X_TS)
        result.outcome, result.success, result.note = outcome, outcome.success, note
        if failure == GRASP:
            result.success = False
        if not result.success:
            if failure is not None:
                result.failure = failure
            elif _dropped(self.X_ES_grasped, self.X_ES_released):
                result.failure = GRASP
            elif not outcome.constraint_ok:
                result.failure = CONSTRAINT
            else:
                result.failure = PLACING
        else:
            result.failure = None
        result.sim_seconds = self.scene.time
        return result


def _dropped(X_ES_grasped: np.ndarray | None, X_ES_released: np.ndarray | None) -> bool:
    """Whether the source left the hand between the grasp and the release (it moved 3 cm in the hand)."""
    if X_ES_grasped is None or X_ES_released is None:
        return False
    return bool(np.linalg.norm(X_ES_grasped[:3, 3] - X_ES_released[:3, 3]) > 0.03)
