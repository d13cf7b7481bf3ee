"""What the simulation needs of a task, read from an exported dataset: meshes, demos, symmetries."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.dataset.native import FRAMES_FILE, META_FILE
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import make_pose
from spot_pipeline.policy.data import Demo, Symmetry, read_dataset, read_symmetries
from spot_pipeline.sim.grasp import TargetSurface
from spot_pipeline.tracking.tracks import poses_from_columns

ARKIT_UP = np.array([0.0, 1.0, 0.0])


@dataclass
class TaskAssets:
    """One task's objects and demonstrations."""

    task: str
    description: str
    source_name: str
    target_name: str
    source: trimesh.Trimesh  # in its own (mesh file) frame
    target: trimesh.Trimesh
    demos: list[Demo]
    up_T: np.ndarray  # (3,) the world's up direction in the target frame, as the demos saw it
    symmetry: Symmetry

    @property
    def starts(self) -> np.ndarray:
        """(D, 4, 4) each demo's first source-in-target pose."""
        return np.stack([d.X_TS[0] for d in self.demos])

    @property
    def up_S(self) -> np.ndarray:
        """(3,) the world's up direction in the source frame, as the source stood at the demos' starts."""
        up = (self.starts[:, :3, :3].transpose(0, 2, 1) @ self.up_T).mean(axis=0)
        return up / np.linalg.norm(up)

    @property
    def finals(self) -> np.ndarray:
        """(D, 4, 4) each demo's last source-in-target pose."""
        return np.stack([d.X_TS[-1] for d in self.demos])

    @cached_property
    def target_surface(self) -> TargetSurface:
        """The target's sampled surface, for grasp clearance (computed once per task)."""
        return TargetSurface.of(self.target)

    def keyframe_paths(self, raised_m: float = 0.0, X_TS: np.ndarray | None = None) -> list[np.ndarray]:
        """Per demo (K, 4, 4) its keyframes; for a source starting raised_m above the table (on a riser),
        without those it passed on its way up below that height; for a source symmetric about its axis
        standing at X_TS, turned about that axis to start in its turn (`_in_turn`)."""
        return [self._in_turn(self._rising(d.X_TS[d.keyframes], raised_m), X_TS) for d in self.demos]

    def nearest_path(self, X_TS: np.ndarray, raised_m: float = 0.0) -> np.ndarray:
        """(K, 4, 4) the keyframes of the demo that started nearest to X_TS, as in keyframe_paths."""
        starts = self.starts[:, :3, 3] + raised_m * self.up_T
        nearest = self.demos[int(np.argmin(np.linalg.norm(starts - X_TS[:3, 3], axis=1)))]
        return self._in_turn(self._rising(nearest.X_TS[nearest.keyframes], raised_m), X_TS)

    def _in_turn(self, path: np.ndarray, X_TS: np.ndarray | None) -> np.ndarray:
        """A symmetric source's tracked turn about its axis is arbitrary, and a policy trained with that
        symmetry keeps the turn it observes: a demo's path as such a source standing at X_TS would follow
        it, turned about its axis so that the path starts in the source's turn. Without this, a grasp is
        judged (and a replay carried out) with the hand where the demo's arbitrary turn put it: on the
        plate's side towards the oven in one demo and away from it in the next."""
        if X_TS is None or not self.symmetry.source_z or not len(path):
            return path
        R = path[0, :3, :3].T @ X_TS[:3, :3]  # the turn from the path's start to X_TS, in the source frame
        return path @ make_pose(Rotation.from_rotvec([0.0, 0.0, np.arctan2(R[1, 0], R[0, 0])]).as_matrix())

    def _rising(self, path: np.ndarray, raised_m: float) -> np.ndarray:
        if raised_m <= 0:
            return path
        heights = (path[:, :3, 3] - path[0, :3, 3]) @ self.up_T
        above = np.flatnonzero(heights[1:] >= raised_m) + 1
        return np.concatenate([path[:1], path[above[0] :] if len(above) else path[:0]])


def _mesh(folder: Path, entry: dict, role: str) -> trimesh.Trimesh:
    relative = entry.get("mesh")
    if not relative:
        raise InputError(folder / META_FILE, f"the {role} object has no mesh (export the dataset again)")
    path = folder / relative
    if not path.is_file():
        raise InputError(path, f"the {role} object's mesh is missing")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many kinds on a broken file
        raise InputError(path, f"unreadable mesh ({exc.__class__.__name__})") from None
    if len(mesh.faces) == 0:
        raise InputError(path, "the mesh has no faces")
    return mesh


def _up_in_target(folder: Path, task: str) -> np.ndarray:
    """The mean world-up direction in the target frame over the task's frames (+z without world poses)."""
    columns = pq.read_table(folder / FRAMES_FILE).to_pydict()
    rows = [i for i, t in enumerate(columns["task"]) if t == task]
    if not rows or "target_wqw" not in columns:
        return np.array([0.0, 0.0, 1.0])
    picked = {k: np.asarray(v)[rows] for k, v in columns.items() if k.startswith("target_w")}
    X_WT = poses_from_columns(picked, "target_w")
    up = np.einsum("nji,j->ni", X_WT[:, :3, :3], ARKIT_UP).mean(axis=0)
    return up / np.linalg.norm(up)


def load_assets(folder: Path) -> list[TaskAssets]:
    """Every task of an exported dataset folder, with its meshes; InputError names what is missing."""
    folder = Path(folder)
    demos = read_dataset(folder)
    meta = json.loads((folder / META_FILE).read_text())
    symmetries = read_symmetries(folder)
    out = []
    for task in meta["tasks"]:
        objects = task.get("objects") or {}
        if "source" not in objects or "target" not in objects:
            raise InputError(folder / META_FILE, f"task {task['task']!r} does not name its source and target")
        out.append(
            TaskAssets(
                task["task"],
                task.get("description") or task["task"],
                objects["source"]["name"],
                objects["target"]["name"],
                _mesh(folder, objects["source"], "source"),
                _mesh(folder, objects["target"], "target"),
                [d for d in demos if d.task == task["task"]],
                _up_in_target(folder, task["task"]),
                symmetries.get(task["task"], Symmetry()),
            )
        )
    return out
