"""Task success and constraints, from the demonstrations: where they ended, how far they tilted, and for a
pour, where the pouring point was while they tilted."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spot_pipeline.geometry import transform_points
from spot_pipeline.sim.assets import TaskAssets
from spot_pipeline.trajectory.canonical import axis_lean

PLACE, POUR = "place", "pour"
POUR_TILT_DEG = 30.0  # demos tilting further than this are pours


@dataclass
class CheckConfig:
    """Tolerances (the manifest's `evaluate:` section may change them)."""

    kind: str = ""  # place | pour; empty: pour when the demos tilt past POUR_TILT_DEG, else place
    tolerance_m: float = 0.02
    tilt_deg: float = 10.0
    pour_fraction: float = 0.75  # a pour must reach this share of the demos' smallest pour tilt


def tilt_deg(X_TS: np.ndarray, up_S: np.ndarray, up_T: np.ndarray) -> np.ndarray:
    """(N,) angle between the source's up axis and the target's, for poses (N, 4, 4)."""
    return np.degrees(axis_lean(X_TS[..., :3, :3].reshape(-1, 3, 3), up_S, up_T))


@dataclass
class Outcome:
    """How one episode went, judged on the settled physics."""

    success: bool
    placed: bool
    constraint_ok: bool
    violation_deg: float  # the largest tilt beyond what the task allows (0 when none)
    position_error_m: float
    final_tilt_deg: float
    poured: bool | None = None


class TaskCheck:
    """A task's success predicate and constraints, from its demos and meshes."""

    def __init__(self, assets: TaskAssets, config: CheckConfig | None = None) -> None:
        self.config = config or CheckConfig()
        self.assets = assets
        self.up_T = assets.up_T
        # The source's up axis: the target's up seen from the source at the demos' starts.
        up_S = np.einsum("nji,j->ni", assets.starts[:, :3, :3], self.up_T).mean(axis=0)
        self.up_S = up_S / np.linalg.norm(up_S)
        tilts = [tilt_deg(d.X_TS, self.up_S, self.up_T) for d in assets.demos]
        self.demo_max_tilt = np.array([t.max() for t in tilts])
        self.kind = self.config.kind or (POUR if np.median(self.demo_max_tilt) > POUR_TILT_DEG else PLACE)
        self.final_tilt = np.array([t[-1] for t in tilts])
        lo, hi = assets.target.bounds
        self.target_radius = float(np.min(hi[:2] - lo[:2]) / 2)
        self.target_top = float((assets.target.vertices @ self.up_T).max())
        self.target_axis = (lo + hi) / 2
        if self.kind == POUR:
            self.spout_S = self._pouring_point()
        # Allowed tilt outside a pour: what the demos did, plus the tolerance.
        self.allowed_tilt = float(np.max(self.demo_max_tilt)) + self.config.tilt_deg

    def _pouring_point(self) -> np.ndarray:
        """(3,) the source point lowest in the target frame at each demo's deepest tilt, averaged in the
        source frame: a kettle's spout tip."""
        vertices = self.assets.source.vertices
        points = []
        for demo in self.assets.demos:
            i = int(np.argmax(tilt_deg(demo.X_TS, self.up_S, self.up_T)))
            height = transform_points(demo.X_TS[i], vertices) @ self.up_T
            points.append(vertices[int(np.argmin(height))])
        return np.median(np.array(points), axis=0)

    def over_target(self, X_TS: np.ndarray) -> np.ndarray:
        """(N,) whether the pouring point is above the target's opening."""
        p = np.einsum("nij,j->ni", X_TS[:, :3, :3], self.spout_S) + X_TS[:, :3, 3]  # (N, 3)
        lateral = p - self.target_axis
        lateral -= np.outer(lateral @ self.up_T, self.up_T)
        return (np.linalg.norm(lateral, axis=-1) < self.target_radius) & (
            p @ self.up_T > self.target_top - 0.01
        )

    def position_error(self, X_TS: np.ndarray) -> float:
        """Distance (m) from the nearest demo's final position; about the up axis only for a target that
        is symmetric about it."""
        finals = self.assets.finals[:, :3, 3]
        p = X_TS[:3, 3]
        if self.assets.symmetry.target_z:

            def cylindrical(q):
                height = q @ self.up_T
                return np.stack([np.linalg.norm(q - np.outer(height, self.up_T), axis=-1), height], axis=-1)

            return float(np.min(np.linalg.norm(cylindrical(finals) - cylindrical(p[None]), axis=-1)))
        return float(np.min(np.linalg.norm(finals - p, axis=-1)))

    def judge(self, held_X_TS: np.ndarray, final_X_TS: np.ndarray, start_X_TS: np.ndarray) -> Outcome:
        """Success from the poses while held (N, 4, 4) and the settled final pose."""
        c = self.config
        tilts = tilt_deg(held_X_TS, self.up_S, self.up_T) if len(held_X_TS) else np.zeros(0)
        final_tilt = float(tilt_deg(final_X_TS[None], self.up_S, self.up_T)[0])
        if self.kind == POUR:
            over = self.over_target(held_X_TS) if len(held_X_TS) else np.zeros(0, bool)
            outside = tilts[~over] if len(tilts) else tilts
            violation = float(max(0.0, (outside.max() if len(outside) else 0.0) - c.tilt_deg))
            needed = c.pour_fraction * float(np.min(self.demo_max_tilt))
            poured = bool(len(tilts) and np.any(over & (tilts >= needed)))
            # Put back down upright, off the target.
            rest = abs(float((final_X_TS[:3, 3] - start_X_TS[:3, 3]) @ self.up_T)) < c.tolerance_m
            placed = bool(rest and final_tilt < c.tilt_deg)
            error = float(np.linalg.norm((final_X_TS[:3, 3] - start_X_TS[:3, 3]) @ self.up_T))
            ok = violation == 0.0
            return Outcome(poured and placed and ok, placed, ok, violation, error, final_tilt, poured)
        violation = float(max(0.0, (tilts.max() if len(tilts) else 0.0) - self.allowed_tilt))
        error = self.position_error(final_X_TS)
        upright_ok = abs(final_tilt - float(np.median(self.final_tilt))) <= c.tilt_deg
        placed = bool(error <= c.tolerance_m and upright_ok)
        ok = violation == 0.0
        return Outcome(placed and ok, placed, ok, violation, error, final_tilt)
