"""Following a hidden object by the hand that holds it: a plate slid into an oven or a pot lowered into a
vase vanishes behind the target while the hand that moves it stays in view."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from spot_pipeline.tracking.model import Observation


@dataclass
class CarryConfig:
    """Which observed points are the hand, and how far it may move the object per frame."""

    in_front_m: float = 0.015  # a point this far in front of the object's rendered surface hides it
    explained_m: float = 0.01  # a point this close to another tracked object's rendered surface is it
    radius_m: float = 0.06  # the hand's points are looked for this close to the grip
    min_points: int = 30  # fewer points than this are no hand
    max_points: int = 800  # the hand's points are thinned to about this many (the ICP's cost)
    max_step_m: float = 0.04  # a grip that moves farther in one frame has been lost, not followed
    fresh_frames: int = 3  # a grip seen longer ago than this does not start a carry
    min_speed_m: float = 0.002  # per frame: an object at rest when it vanished is not being carried
    partly_hidden: float = 0.85  # below this unhidden share a held object's motion is taken from the hand
    min_framed: float = 0.5  # an object with less of its image box inside the picture is not followed
    leaving: float = 0.03  # ... nor one whose share inside the picture shrank this much in a frame
    prefer_hand: float = 0.02  # ... unless starting from the usual prediction fits better by this
    back_m: float = 0.01  # a hand this much nearer to where the carry began than it got is going back
    icp_iterations: int = 30
    tukey_m: float = 0.005  # the ICP's Tukey width: points farther off their partner's plane do not pull
    reemerge: float = 0.1  # a carried object whose unhidden share grows this much, unseen, is let go


def _to_world(points_C: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    return points_C @ X_WC[:3, :3].T + X_WC[:3, 3]


def _unexplained(depth: np.ndarray, occluder: np.ndarray | None, explained_m: float) -> np.ndarray:
    """Valid pixels of a depth image whose depth no other tracked object's rendered surface accounts for."""
    keep = depth > 0
    if occluder is not None:
        keep &= ~((occluder > 0) & (np.abs(depth - occluder) < explained_m))
    return keep


def grip_points(obs: Observation, rendered: np.ndarray, X_WC: np.ndarray, config: CarryConfig) -> np.ndarray:
    """(M, 3) world points of what covers the object in front of it and is no other tracked object:
    the hand holding it, where one does."""
    depth = obs.depth
    cover = (
        (rendered > 0)
        & (depth < rendered - config.in_front_m)
        & _unexplained(depth, obs.occluder, config.explained_m)
    )
    return _to_world(obs.points_C[cover], X_WC)


def _normals(points: np.ndarray, neighbours: int = 12) -> np.ndarray:
    """(M, 3) unit normals of a point cloud (M, 3): the least spread direction of each point's neighbours."""
    _, index = cKDTree(points).query(points, k=min(neighbours, len(points)))
    around = points[index] - points[index].mean(axis=1, keepdims=True)  # (M, k, 3)
    _, vectors = np.linalg.eigh(np.einsum("mki,mkj->mij", around, around))
    return vectors[:, :, 0]


def _point_to_plane_shift(
    points: np.ndarray,
    onto: np.ndarray,
    start: np.ndarray,
    config: CarryConfig,
    surface: tuple[cKDTree, np.ndarray] | None = None,
) -> np.ndarray | None:
    """(3,) translation that lays points (M, 3) on the surface through `onto` (K, 3): a point-to-plane
    ICP with Tukey weights, translation only; None when too few points find a partner.

    Open3D's ICP would do, but its threads make the result differ from run to run, and a cached
    pipeline must give the same tracks twice."""
    tree, normals = surface or (cKDTree(onto), _normals(onto))  # (a search tree, (K, 3) normals) of onto
    offset = np.array(start, np.float64)
    for _ in range(config.icp_iterations):
        distance, match = tree.query(points + offset, distance_upper_bound=config.max_step_m / 2)
        paired = np.isfinite(distance)
        if paired.mean() < 0.5:
            return None
        n = normals[match[paired]]  # (P, 3)
        residual = np.einsum("pi,pi->p", n, onto[match[paired]] - points[paired] - offset)  # (P,)
        weight = np.clip(1 - (residual / config.tukey_m) ** 2, 0, None) ** 2
        normal_matrix = (n * weight[:, None]).T @ n + 1e-6 * np.eye(3)
        step = np.linalg.solve(normal_matrix, (n * weight[:, None]).T @ residual)
        offset += step
        if np.linalg.norm(step) < 1e-4:
            break
    return offset


def let_go_index(grips: np.ndarray, since_farthest: np.ndarray, back_m: float) -> int:
    """Which of a carry's grip positions (M, 3), the last one heading back, is where the hand let go:
    the last that lay about as far from the last one as the grip did while it held the object at the
    end (the median over `since_farthest` (M,), the frames since it reached farthest, less back_m / 2
    for the grip's jitter). A last move across the way it leaves (a plate lowered onto its shelf once
    inside the oven) is kept; measured as the reach from where the carry began, it would be lost."""
    away = np.linalg.norm(grips - grips[-1], axis=1)  # (M,)
    holding = float(np.median(away[since_farthest])) if since_farthest.any() else float(away.max())
    return int(np.nonzero(away >= holding - back_m / 2)[0][-1])


class HandCarry:
    """The grip of a hand on an object, followed by ICP of the points near it, frame to frame and then
    onto the hand as it was when the carry began; the object is where it was when the carry began,
    moved as far as the grip has moved since."""

    def __init__(
        self, X_WO: np.ndarray, grip_O: np.ndarray, obs: Observation, X_WC: np.ndarray, config: CarryConfig
    ) -> None:
        self.config = config
        self.X_WO_start = np.array(X_WO, np.float64)
        self.grip_W = X_WO[:3, :3] @ grip_O + X_WO[:3, 3]  # (3,)
        self.points_W = self._near_grip(obs, X_WC, config.radius_m + config.max_step_m)
        self.template_W = self.points_W  # the hand as it held the object when the carry began
        self.template_surface = (
            (cKDTree(self.template_W), _normals(self.template_W)) if len(self.template_W) else None
        )
        self.least_visible = 1.0  # the smallest unhidden share of the object while carried
        self.start_W = self.grip_W.copy()
        self.farthest: tuple = (0.0, self.X_WO_start, -1)  # (grip's reach, X_WO there, frame)
        self.most_hidden: tuple = (self.X_WO_start, -1)  # (X_WO, frame) where least of it was unhidden
        self.path: list[tuple[np.ndarray, np.ndarray, int]] = []  # (grip_W, X_WO, frame) per frame followed

    def let_go(self) -> tuple[np.ndarray, int]:
        """(X_WO, frame) where the hand, now heading back, let go of the object (`let_go_index`)."""
        grips = np.array([grip for grip, _, _ in self.path])
        since = np.array([frame >= self.farthest[2] for _, _, frame in self.path])
        _, X_WO, frame = self.path[let_go_index(grips, since, self.config.back_m)]
        return X_WO, frame

    def pose(self) -> np.ndarray:
        """(4, 4) X_WO of the object now: its start pose shifted with the grip (the hand's rigid hold,
        measured from the start, so that a refinement that lagged does not carry its lag on)."""
        X_WO = self.X_WO_start.copy()
        X_WO[:3, 3] += self.grip_W - self.start_W
        return X_WO

    def _near_grip(self, obs: Observation, X_WC: np.ndarray, radius: float) -> np.ndarray:
        """(M, 3) world points within `radius` of the grip that no other tracked object accounts for."""
        X_CW = np.linalg.inv(X_WC)
        grip_C = X_CW[:3, :3] @ self.grip_W + X_CW[:3, 3]
        if grip_C[2] <= radius:
            return np.zeros((0, 3))
        # Only the pixels a ball of that radius about the grip can cover.
        w, h = obs.size
        reach = radius / (grip_C[2] - radius) * obs.K[0, 0]
        u, v = (
            obs.K[0, 0] * grip_C[0] / grip_C[2] + obs.K[0, 2],
            obs.K[1, 1] * grip_C[1] / grip_C[2] + obs.K[1, 2],
        )
        x0, x1 = int(np.clip(u - reach, 0, w)), int(np.clip(u + reach + 1, 0, w))
        y0, y1 = int(np.clip(v - reach, 0, h)), int(np.clip(v + reach + 1, 0, h))
        window = (slice(y0, y1), slice(x0, x1))
        occluder = None if obs.occluder is None else obs.occluder[window]
        keep = _unexplained(obs.depth[window], occluder, self.config.explained_m)
        points = _to_world(obs.points_C[window][keep], X_WC)
        points = points[np.linalg.norm(points - self.grip_W, axis=1) < radius]
        return points[:: max(-(-len(points) // self.config.max_points), 1)]

    def follow(self, obs: Observation, X_WC: np.ndarray) -> np.ndarray | None:
        """(3,) how far the grip moved in the world since the last frame; None once there is no hand to
        follow (too few points, or a jump no hand makes in one frame)."""
        config = self.config
        previous = self.points_W
        if len(previous) < config.min_points:
            return None
        # This frame's points near the grip are matched to the last frame's, kept wider by one frame's
        # reach: a hand going into hiding only loses points, so each of this frame's has a match.
        current = self._near_grip(obs, X_WC, config.radius_m)
        if len(current) < config.min_points:
            return None
        # The start: how far the middle of what lies near the grip moved (exact for a hand wholly near it;
        # a hand seen face on pins its slide along the face no other way).
        before = previous[np.linalg.norm(previous - self.grip_W, axis=1) < config.radius_m]
        start = (
            before.mean(axis=0) - current.mean(axis=0) if len(before) >= config.min_points else np.zeros(3)
        )
        step = _point_to_plane_shift(current, previous, start, config)
        if step is None:
            return None
        # Frame to frame the matching drifts a few mm a frame along surfaces that do not pin it (an arm
        # reaching into an oven), even while the hand rests. The hand holds still on the object, so its
        # points are matched, from there, to the hand as it was when the carry began, moved by the
        # grip's shift so far.
        so_far = self.grip_W - self.start_W
        offset = _point_to_plane_shift(current, self.template_W, step - so_far, config, self.template_surface)
        # Too little of the first hand left in view: this frame's points came from the last frame's by
        # the opposite of the step.
        shift = -step if offset is None else -offset - so_far
        if np.linalg.norm(shift) > config.max_step_m:
            return None
        moved = self.grip_W + shift
        self.grip_W = moved
        self.points_W = self._near_grip(obs, X_WC, config.radius_m + config.max_step_m)
        return shift
