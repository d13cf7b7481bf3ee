"""Frame-to-frame tracking of one object: constant-velocity prediction, refinement, lose and recover."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline.geometry import interpolate, invert
from spot_pipeline.render import square_box
from spot_pipeline.tracking.carry import HandCarry, grip_points
from spot_pipeline.tracking.config import TrackConfig
from spot_pipeline.tracking.model import Observation, TrackedObject
from spot_pipeline.tracking.redetect import colour_candidates, colour_histogram
from spot_pipeline.tracking.reference import Reference
from spot_pipeline.tracking.refine import RefineConfig, refine
from spot_pipeline.tracking.register import register
from spot_pipeline.tracking.score import confidence, score_poses
from spot_pipeline.tracking.spin import best_spin, spun, turn_gain

TRACKED, LOST, REINIT = "tracked", "lost", "reinit"
SAME_START_M = 0.002  # refinements started this close end in the same place: one is enough


@dataclass
class TrackStep:
    """The tracker's answer for one frame."""

    X_CO: np.ndarray
    X_WO: np.ndarray
    confidence: float
    status: str
    rendered: np.ndarray  # (H, W) rendered z-depth at the reported pose (0 off the object)
    carried: bool = False  # lost from view, the pose follows the hand that holds it
    # (n, X_WO): the n frames before this one were the hand leaving, not the object: it stayed at X_WO
    retract: tuple[int, np.ndarray] | None = None
    # (n, X_OO'): the n frames before this one had the object turned about its near-symmetry axis the
    # way this frame found out (a mug's handle first seen): their poses are X_CO · X_OO'
    turn_back: tuple[int, np.ndarray] | None = None


def _perturbations(seed: int = 0) -> list[np.ndarray]:
    """Small pose offsets (object frame) for a local search: rotations up to 20°, shifts up to 3 cm."""
    rng = np.random.default_rng(seed)
    out = []
    for angle, shift in (
        (0.0, 0.0),
        (np.radians(10), 0.0),
        (np.radians(20), 0.0),
        (0.0, 0.015),
        (0.0, 0.03),
        (np.radians(12), 0.02),
    ):
        for _ in range(1 if angle == 0 and shift == 0 else 2):
            X = np.eye(4)
            axis = rng.normal(size=3)
            X[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
            direction = rng.normal(size=3)
            X[:3, 3] = direction / np.linalg.norm(direction) * shift
            out.append(X)
    return out


class ObjectTracker:
    """Tracks one object through a capture, given its frame-0 pose."""

    def __init__(self, obj: TrackedObject, X_WO: np.ndarray, config: TrackConfig | None = None) -> None:
        self.obj, self.config = obj, config or TrackConfig()
        self.history = [np.array(X_WO, np.float64)]  # world poses of the last frames
        self.status = TRACKED
        self.lost_frames = 0
        self.next_search = 0  # lost frames until the next wide search
        self.wait = self.config.search_every
        self.colours = colour_histogram(obj)
        self.pending_turn = 0
        # The first frame whose turn about the near-symmetry axis nothing has shown since: a turn found
        # later was already wrong there. A re-detection, a turn taken or a view that shows the turn
        # moves it on.
        self.unshown_since = 0
        self.last_seen = self.history[-1]
        self.frames = 0
        self.perturbations = _perturbations()
        self.hidden = False  # whether the last pose judged lay mostly behind something nearer
        self.visible = 1.0  # the unhidden share of the object at the last pose judged
        self.grip_S: np.ndarray | None = None  # (3,) where a hand last covered the object, object frame
        self.grip_frame = -1
        self.moving_frame = -1  # the last frame the tracked object was seen moving
        self.carry: HandCarry | None = None
        self.retract: tuple[int, np.ndarray] | None = None  # (last frames to take back, X_WO for them)
        self.last_frame: tuple[Observation, np.ndarray] | None = None  # (observation, X_WC)
        self.reported_visible = 1.0  # the unhidden share at the last reported pose
        self.framed = 1.0  # the share of the object's image box inside the picture, at the last pose
        self.reference = Reference()  # lose, recover and min_colour are shares of what it reaches

    def _predict(self) -> np.ndarray:
        if len(self.history) < 2 or self.status == LOST:
            return self.history[-1]
        previous, last = self.history[-2], self.history[-1]
        centre = self.obj.centre_O
        moved = (last[:3, :3] @ centre + last[:3, 3]) - (previous[:3, :3] @ centre + previous[:3, 3])
        if np.linalg.norm(moved) < self.config.still_m:
            moved = np.zeros(3)
        turn = interpolate(np.eye(4), last @ invert(previous), self.config.spin_velocity)[:3, :3]
        X = last.copy()  # rotate about the centre by part of the last turn, move the centre on
        X[:3, :3] = turn @ last[:3, :3]
        X[:3, 3] = (last[:3, :3] @ centre + last[:3, 3]) + self.config.velocity * moved - X[:3, :3] @ centre
        return X

    def _judge(
        self, obs: Observation, X_CO: np.ndarray, strict: bool = False
    ) -> tuple[float, bool, np.ndarray]:
        """(confidence, whether enough of the object is in view and unhidden to judge, rendered depth);
        `strict` when a lost object would be taken back (see `score.compare`)."""
        fit, visible, rendered = confidence(obs, self.obj, X_CO, strict)
        self.visible = visible
        enough = int((rendered > 0).sum()) >= 20
        self.hidden = enough and visible < self.config.min_visible
        judged = enough and visible >= self.config.min_visible
        return fit, judged, rendered

    def _better_of(
        self, obs: Observation, refined: tuple, X_CO: np.ndarray
    ) -> tuple[np.ndarray, float, bool, np.ndarray]:
        """The refined (X_CO, fit, judged, rendered), or X_CO's where it fits the depth better."""
        visible, hidden = self.visible, self.hidden
        fit, judged, rendered = self._judge(obs, X_CO)
        if judged and fit > refined[1]:
            return X_CO, fit, judged, rendered
        self.visible, self.hidden = visible, hidden
        return refined

    def _reachable(self, X_CO: np.ndarray, X_CW: np.ndarray) -> bool:
        """Whether the object could have got from where it was last seen to X_CO in the frames since:
        a re-detection elsewhere is a different thing that looks alike."""
        seen = self.history[-1] if self.lost_frames == 0 else self.last_seen
        centre = self.obj.centre_O
        here = invert(X_CW) @ np.r_[X_CO[:3, :3] @ centre + X_CO[:3, 3], 1.0]
        there = seen[:3, :3] @ centre + seen[:3, 3]
        reach = min(
            self.config.max_jump_m + self.config.lost_speed_m * self.lost_frames, self.config.max_reach_m
        )
        return float(np.linalg.norm(here[:3] - there)) <= reach

    def _mask_pose(self, obs: Observation, mask: np.ndarray, X_CO: np.ndarray) -> np.ndarray:
        """X_CO moved so the object's centre sits at the mask's median point (for a reach test)."""
        points = obs.points_C[mask & obs.valid]
        moved = X_CO.copy()
        if len(points):
            moved[:3, 3] += np.median(points, axis=0) - (X_CO[:3, :3] @ self.obj.centre_O + X_CO[:3, 3])
        return moved

    def _colour(self, obs: Observation, X_CO: np.ndarray) -> float:
        """Colour agreement of the posed mesh with the image (1 without colours, 0 behind the camera)."""
        box = self.obj.box(obs.K, X_CO)
        if box is None or obs.rgb is None or not self.obj.renderer.has_colour:
            return float(box is not None)
        return float(score_poses(obs, self.obj, X_CO[None], square_box(box), 40).colour[0])

    def _colours_agree(self, obs: Observation, X_CO: np.ndarray) -> bool:
        """Whether the posed mesh's colours match the image (depth alone is fooled by a table top)."""
        return self._colour(obs, X_CO) >= self.reference.share(self.config.min_colour, "colour")

    def _colours_hold(self, obs: Observation, X_CO: np.ndarray, X_CW: np.ndarray) -> bool:
        """Whether a tracked pose's colours agree with the image and it lies as flat as it did, when the
        config asks for it."""
        if not self.config.hold_colours:
            return True
        return self._lies_flat(X_CO, X_CW) and self._colours_agree(obs, X_CO)

    def _lies_flat(self, X_CO: np.ndarray, X_CW: np.ndarray) -> bool:
        """For a flat object (hold_colours), whether the pose's z axis points where it did: on a table it
        only slides, and a pose tilted out of its plane fits a hand or the object on it (a coaster found
        again 10° tilted and 3 cm off under a mug set on it)."""
        if not self.config.hold_colours:
            return True
        up_before, up_now = self.history[-1][:3, 2], (invert(X_CW) @ X_CO)[:3, 2]
        return float(up_before @ up_now) >= np.cos(np.radians(self.config.flat_tilt_deg))

    def _search(
        self, obs: Observation, X_CO: np.ndarray, redetect: Callable | None, X_CW: np.ndarray
    ) -> np.ndarray | None:
        """A wider search when refinement from the prediction fails: perturbed starts, then re-detection;
        the pose found, or None when nothing reaches the recover threshold."""
        cheap = RefineConfig(renders=2, iterations=3, window_px=(6, 4, 2), cells=28, max_points=200)
        best, best_fit = None, -1.0
        for offset in self.perturbations:
            candidate = refine(obs, self.obj, X_CO @ offset, cheap).X_CO
            fit, judged, _ = self._judge(obs, candidate, strict=True)
            # Depth alone is fooled by whatever surface lies near the held pose (the table under a plant
            # the hand lifted away): what is taken back must show the object's colours, as a re-detection
            # must.
            if (
                judged
                and fit > best_fit
                and self._colours_hold(obs, candidate, X_CW)
                and self._colours_agree(obs, candidate)
            ):
                best, best_fit = candidate, fit
        recover = self.reference.share(self.config.recover)
        if best_fit < recover:
            masks = list(colour_candidates(obs, self.obj, self.colours)) if self.colours is not None else []
            found = redetect() if redetect is not None else None
            masks += [found] if found is not None and found.any() else []
            for mask in masks:
                if not self._reachable(self._mask_pose(obs, mask, X_CO), X_CW):
                    continue  # too far from where it was last seen: not worth registering
                registered = register(
                    Observation(obs.depth, obs.K, obs.rgb, mask), self.obj, self.config.redetect
                )
                if (
                    registered is not None
                    and self._reachable(registered.X_CO, X_CW)
                    and self._colours_agree(obs, registered.X_CO)
                    and self._lies_flat(registered.X_CO, X_CW)
                ):
                    fit, judged, _ = self._judge(obs, registered.X_CO, strict=True)
                    if judged and fit > best_fit:
                        best, best_fit = registered.X_CO, fit
                if best_fit >= recover:
                    break
        if best is None or best_fit < recover:
            return None
        return refine(obs, self.obj, best, self.config.refine).X_CO

    def step(self, obs: Observation, X_WC: np.ndarray, redetect: Callable | None = None) -> TrackStep:
        """Track into the next frame; `redetect()` may return the object's mask when it is lost."""
        config = self.config
        lose, recover = self.reference.share(config.lose), self.reference.share(config.recover)
        X_CW = invert(X_WC)
        carried, X_CO_hand = False, None
        if config.carry is not None and self.status == TRACKED:
            X_CO_hand = self._hand_prediction(obs, X_WC)
        elif self.carry is not None:
            carried = self._carry_on(obs, X_WC)
        retract, self.retract = self.retract, None
        turn_back = None
        X_CO_pred = X_CW @ self._predict()
        if self.status == LOST and self.hidden and (self.lost_frames + 1) % config.search_every_max:
            # Lost behind something nearer: only a look at the held pose until it may be seen again
            # (and the usual search now and then, in case the held pose is the thing that is wrong).
            fit, judged, rendered = self._judge(obs, X_CO_pred)
            if self.hidden:
                self.lost_frames += 1
                self.frames += 1
                return TrackStep(X_CO_pred, X_WC @ X_CO_pred, 0.0, LOST, rendered, carried, retract)
        X_CO = refine(obs, self.obj, X_CO_pred, config.refine).X_CO
        fit, judged, rendered = self._judge(obs, X_CO, strict=self.status == LOST)
        if config.keep_better_fit and self.status == TRACKED:
            X_CO_still = X_CW @ self.history[-1]
            X_CO, fit, judged, rendered = self._better_of(obs, (X_CO, fit, judged, rendered), X_CO_still)
        apart = X_CO_hand is not None and np.linalg.norm(X_CO_hand[:3, 3] - X_CO_pred[:3, 3]) > SAME_START_M
        if apart:
            # Sliding into hiding, what is left in view may not say how far the object went (a plate's
            # face as it enters the oven): where the evidence cannot tell, the hand that holds it does.
            X_CO_h = refine(obs, self.obj, X_CO_hand, config.refine).X_CO
            visible = self.visible
            fit_h, judged_h, rendered_h = self._judge(obs, X_CO_h)
            if judged_h and fit_h >= fit - config.carry.prefer_hand:
                X_CO, fit, judged, rendered = X_CO_h, fit_h, judged_h, rendered_h
            else:
                self.visible = visible
        self.frames += 1
        if self.frames == 1 and judged:
            # The first frame is the one the object was segmented and registered in: what it shows
            # there is what this object looks like in this capture, before any check asks for more.
            self.reference.note(fit, self.visible, lambda: self._colour(obs, X_CO))
        centre = self.obj.centre_O
        jump = np.linalg.norm((X_CO[:3, :3] - X_CO_pred[:3, :3]) @ centre + X_CO[:3, 3] - X_CO_pred[:3, 3])
        if config.hold_colours and judged and self.visible < config.colour_visible and jump > config.still_m:
            # Mostly hidden, a flat object's colours cannot tell whether the refinement slid it along the
            # table with what covers it (a coaster drawn 16 cm after a passing mug): it stays predicted.
            X_CO, jump = X_CO_pred, 0.0
            fit, judged, rendered = self._judge(obs, X_CO)
        reported_visible = self.visible
        # A refinement that lands farther from the prediction than a hand moves an object in a frame, or
        # where the image has other colours, has slid onto something else (the phone whipping away, a
        # coaster along the table): that is a loss, not a motion.
        if (
            self.status == TRACKED
            and judged
            and fit >= lose
            and jump <= config.max_jump_m
            and (self.visible < config.colour_visible or self._colours_hold(obs, X_CO, X_CW))
        ):
            status = TRACKED
            spin_due = config.spin_every and self.frames % config.spin_every == 0 and not self.obj.symmetric_z
            if spin_due and fit >= recover:
                check = best_spin(obs, self.obj, X_CO, self.obj.spin_axis)
                turn, steps = check.turn, 24
                # A turn is taken only when two checks in a row agree on it (a passing hand can fool one).
                gap = (turn - self.pending_turn + steps // 2) % steps - steps // 2
                confirmed = turn != 0 and self.pending_turn != 0 and abs(gap) <= 1
                self.pending_turn = 0 if confirmed else turn
                if check.evident:
                    self.unshown_since = self.frames - 1
                if confirmed:
                    X_turned = refine(obs, self.obj, check.X_CO, config.refine).X_CO
                    fit_turned, judged_turned, rendered_turned = self._judge(obs, X_turned)
                    gain = turn_gain(obs, self.obj, X_CO, X_turned)  # refined, it must still explain more
                    if judged_turned and fit_turned >= lose and gain > 0:
                        X_CO, fit, judged, rendered = X_turned, fit_turned, judged_turned, rendered_turned
                        reported_visible = self.visible
                        turn_back = self._turn_back(turn * 2 * np.pi / steps)
        elif self.status == LOST and judged and fit >= recover and self._colours_hold(obs, X_CO, X_CW):
            status = REINIT
        else:
            if self.status == TRACKED:
                self.lost_frames, self.next_search, self.wait = 0, 0, config.search_every
                self.last_seen = self.history[-1]
                if self.carry is None and self.hidden:  # gone behind something, not out of the picture
                    self._start_carry(obs, X_WC, X_CO_pred)
            else:
                self.lost_frames += 1
            found = None
            # Behind something nearer (a plate in the oven, a plant in its vase) the object cannot be found:
            # searching there costs much and gains nothing, so it is done only now and then.
            hidden_now = self.hidden and (self.lost_frames == 0 or self.lost_frames % config.search_every_max)
            if (
                self.lost_frames >= self.next_search
                and not hidden_now
                and self.obj.in_view(obs.K, X_CO_pred, obs.size)
            ):
                found = self._search(obs, X_CO_pred, redetect, X_CW)
                if found is None:  # searching costs; an object that stays hidden is looked for less often
                    self.next_search = self.lost_frames + self.wait
                    self.wait = min(int(1.5 * self.wait) + 1, config.search_every_max)
            if found is not None:
                X_CO, status = found, REINIT
            else:
                X_CO, status = X_CO_pred, LOST  # hold the prediction: nothing trustworthy was seen
            fit, judged, rendered = self._judge(obs, X_CO)
            reported_visible = self.visible
        self.status = LOST if status == LOST else TRACKED
        if status == TRACKED and judged:
            self.reference.note(fit, reported_visible, lambda: self._colour(obs, X_CO))
        X_WO = X_WC @ X_CO
        self.reported_visible, self.last_frame = reported_visible, (obs, X_WC)
        if self.status == TRACKED:
            if reported_visible >= config.carry.partly_hidden if config.carry else True:
                self.carry = None  # in plain view: the object's own evidence leads
            if config.carry is not None and judged:
                self._note_grip(obs, X_WC, X_CO, rendered)
                centre = self.obj.centre_O
                moved = (
                    (X_WO[:3, :3] - self.history[-1][:3, :3]) @ centre + X_WO[:3, 3] - self.history[-1][:3, 3]
                )
                if status == TRACKED and np.linalg.norm(moved) >= config.carry.min_speed_m:
                    self.moving_frame = self.frames
        # After a re-initialisation the jump from the held pose is no motion to carry forward.
        self.history = [X_WO] if status == REINIT else [*self.history[-1:], X_WO]
        if status == REINIT:
            self.unshown_since = self.frames - 1
        return TrackStep(
            X_CO, X_WO, float(fit if judged else 0.0), status, rendered, carried, retract, turn_back
        )

    def _turn_back(self, angle: float) -> tuple[int, np.ndarray] | None:
        """(n, X_OO'): the turn by `angle` about the axis for the frames since the turn was last shown,
        which tracked the same wrong turn (a body of revolution's turn is not seen in its shape)."""
        count, self.unshown_since = self.frames - 1 - self.unshown_since, self.frames - 1
        return (count, spun(np.eye(4), self.obj.spin_axis, np.array([angle]))[0]) if count > 0 else None

    def _note_grip(self, obs: Observation, X_WC: np.ndarray, X_CO: np.ndarray, rendered: np.ndarray) -> None:
        """Remember where a hand covers the tracked object (its median point, in the object frame)."""
        points_W = grip_points(obs, rendered, X_WC, self.config.carry)
        if len(points_W) >= self.config.carry.min_points:
            X_OW = invert(X_WC @ X_CO)
            self.grip_S = X_OW[:3, :3] @ np.median(points_W, axis=0) + X_OW[:3, 3]
            self.grip_frame = self.frames

    def _hand_prediction(self, obs: Observation, X_WC: np.ndarray) -> np.ndarray | None:
        """X_CO where the hand has taken the object when the object, moving with a hand on it, is partly
        hidden; None otherwise (or when the hand is not found)."""
        framed, self.framed = self.framed, self._framed_share(obs, invert(X_WC) @ self.history[-1])
        if self.framed < max(framed - self.config.carry.leaving, self.config.carry.min_framed):
            self.carry = None  # leaving the picture (the phone turned away), not going behind something
            return None
        if self.carry is None:
            if self.last_frame is None or self.reported_visible >= self.config.carry.partly_hidden:
                return None
            last_obs, last_X_WC = self.last_frame
            self._start_carry(last_obs, last_X_WC, invert(last_X_WC) @ self.history[-1])
            if self.carry is None:
                return None
        if self.carry.follow(obs, X_WC) is None:
            self.carry = None
            return None
        return invert(X_WC) @ self.carry.pose()

    def _framed_share(self, obs: Observation, X_CO: np.ndarray) -> float:
        """Share of the object's image box that lies inside the picture."""
        box = self.obj.box(obs.K, X_CO, pad=0.0)
        if box is None:
            return 0.0
        w, h = obs.size
        inside = max(min(box[2], w) - max(box[0], 0), 0) * max(min(box[3], h) - max(box[1], 0), 0)
        return inside / max((box[2] - box[0]) * (box[3] - box[1]), 1e-9)

    def _start_carry(self, obs: Observation, X_WC: np.ndarray, X_CO: np.ndarray) -> None:
        """Start following the hand on an object that is moving with a hand on it."""
        config = self.config.carry
        if config is None or self.grip_S is None:
            return
        if max(self.frames - self.grip_frame, self.frames - self.moving_frame) > config.fresh_frames:
            return
        self.carry = HandCarry(X_WC @ X_CO, self.grip_S, obs, X_WC, config)

    def _carry_on(self, obs: Observation, X_WC: np.ndarray) -> bool:
        """Move the held pose with the hand; whether it was moved. The hand no longer holds the object
        when it has gone, or when it would bring the object out into view (where it is not seen)."""
        if self.carry.follow(obs, X_WC) is None:
            self.carry = None
            return False
        X_WO = self.carry.pose()  # a hidden object's turn cannot be seen: only the grip's shift is followed
        fit, _, _ = self._judge(obs, invert(X_WC) @ X_WO)
        carry, config = self.carry, self.config.carry
        if self.visible <= carry.least_visible:
            carry.least_visible, carry.most_hidden = self.visible, (X_WO, self.frames)
        reach = float(np.linalg.norm(carry.grip_W - carry.start_W))
        if reach >= carry.farthest[0]:
            carry.farthest = (reach, X_WO, self.frames)
        carry.path.append((carry.grip_W.copy(), X_WO, self.frames))
        # Let go: the hand heads back the way it came, or would bring the object out into view where it
        # is not seen. What goes into hiding is not taken out unseen: the object stays where the hand
        # let it go or, brought out, where it was most hidden; the frames since then were the hand
        # leaving, and are taken back.
        back = reach < carry.farthest[0] - config.back_m
        out = self.visible > carry.least_visible + config.reemerge and fit < self.reference.share(
            self.config.recover
        )
        if back or out:
            self.carry = None
            X_WO, frame = carry.let_go() if back else carry.most_hidden
            self.history[-1] = X_WO
            self.retract = (self.frames - frame - 1, X_WO)
            return False
        self.history[-1] = X_WO
        return True
