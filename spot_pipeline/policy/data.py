"""Training data from exported datasets: episodes, their keyframe samples, and pose encoding."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from spot_pipeline.dataset.native import EPISODES_FILE, FRAMES_FILE, META_FILE
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import rotation_distance, rotation_from_6d
from spot_pipeline.hashing import sha256_file, sha256_text
from spot_pipeline.tracking.tracks import POSE_COLUMNS, poses_from_columns


@dataclass
class Demo:
    """One exported episode: the source-in-target pose per frame with its labels."""

    task: str
    description: str
    X_TS: np.ndarray  # (T, 4, 4)
    is_keyframe: np.ndarray  # (T,) bool
    end_state: np.ndarray  # (T,) bool
    stage: np.ndarray  # (T,) int
    name: str = ""
    capture: str = ""  # the capture it was exported from

    @property
    def keyframes(self) -> np.ndarray:
        """Frame indices of the keyframes, the first and last frames always among them."""
        keys = set(np.nonzero(self.is_keyframe)[0].tolist()) | {0, len(self.X_TS) - 1}
        return np.array(sorted(keys))


@dataclass(frozen=True)
class Symmetry:
    """Which object looks the same turned about its own z axis (declared in the manifest)."""

    target_z: bool = False
    source_z: bool = False
    # The task is the same for any turn of the target about z, though it does not look the same (the
    # mug a kettle pours into): the policy faces its samples as for a symmetric target, nothing else.
    target_turn: bool = False

    @property
    def faced(self) -> bool:
        """Whether a sample is turned about the target's axis to face the source."""
        return self.target_z or self.target_turn


RETURN_M = 0.03  # a task whose demos end this close to where they started, in the median, ends where it began


def ends_where_it_began(demos: list[Demo], within_m: float = RETURN_M) -> bool:
    """Whether a task's demos put the source back where it stood (in the target's frame)."""
    gaps = [np.linalg.norm(d.X_TS[-1, :3, 3] - d.X_TS[0, :3, 3]) for d in demos]
    return bool(np.median(gaps) <= within_m)


def seen_start(obs: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """Encoded observations (B, observed, 9) whose first pose is the episode's start, as the networks
    see them: the start's position where the sample's task ends where it began (`returns`, (B,)), the
    range's middle elsewhere, and the identity's rotation always. Where the task ends does not depend
    on the start, a start the demos did not cover would otherwise stay unfamiliar all episode long;
    and 8 demos sample the start's turn too sparsely for a network to interpolate."""
    position = obs[:, 0, :3] * returns[:, None].to(obs.dtype)
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=obs.dtype).expand(len(obs), 6)
    return torch.cat([torch.cat([position, identity], dim=-1)[:, None], obs[:, 1:]], dim=1)


def current_only(obs: torch.Tensor, returns: torch.Tensor, observe_start: bool) -> torch.Tensor:
    """Encoded observations (B, observed, 9) as the end-state classifier sees them: the earlier
    keyframes replaced by the current pose, except in the samples whose task ends where it began
    (`returns`, (B,)); the start, where observed, as `seen_start` left it."""
    first = int(observe_start)
    earlier = obs[:, first:-1]
    now = obs[:, -1:].expand_as(earlier)
    out = obs.clone()
    out[:, first:-1] = torch.where(returns[:, None, None], earlier, now)
    return out


def network_views(
    obs: torch.Tensor, obs_now: torch.Tensor, returns: torch.Tensor, observe_start: bool, history: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """Encoded observations (B, observed, 9) for the denoiser and (B, observed, 9) for the end-state
    classifier → as each sees them: the start as `seen_start` leaves it (where observed), and the
    classifier's earlier keyframes as `current_only` leaves them unless it is shown the history."""
    if observe_start:
        obs, obs_now = seen_start(obs, returns), seen_start(obs_now, returns)
    if not history:
        obs_now = current_only(obs_now, returns, observe_start)
    return obs, obs_now


def rotation_z(angle: torch.Tensor) -> torch.Tensor:
    """(B,) angles → (B, 4, 4) turns about z."""
    c, s = angle.cos(), angle.sin()
    X = torch.eye(4, dtype=angle.dtype).repeat(len(angle), 1, 1)
    X[:, 0, 0], X[:, 0, 1], X[:, 1, 0], X[:, 1, 1] = c, -s, s, c
    return X


def facing_turn(X_faced: torch.Tensor, symmetric: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) turns about the target's z axis that bring a source position (the episode's start or the
    current pose) to the target's +x half-plane, for the samples whose target is symmetric about z
    (identity for the others).

    Every turn of such a target is the same scene, so a sample is expressed in the one turn that faces
    the source: the network then never has to learn the symmetry from augmented copies."""
    azimuth = torch.atan2(X_faced[:, 1, 3], X_faced[:, 0, 3])
    azimuth = torch.where(symmetric, azimuth, torch.zeros_like(azimuth))
    return rotation_z(-azimuth)


def facing_turns(
    start: torch.Tensor, current: torch.Tensor, symmetric: torch.Tensor, face_start: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 4, 4) twice: the turn a sample is seen in by the diffusion (facing the episode's start, or the
    current pose) and by the end-state classifier (facing the current pose: whether the task is done
    depends only on where the source is relative to the axis)."""
    turn_now = facing_turn(current, symmetric)
    return (facing_turn(start, symmetric) if face_start else turn_now), turn_now


def read_symmetries(folder: Path) -> dict[str, Symmetry]:
    """Per task, the objects' symmetries as the export recorded them from the manifest."""
    meta = json.loads((Path(folder) / META_FILE).read_text())
    out = {}
    for task in meta.get("tasks", []):
        objects = task.get("objects") or {}
        target = objects.get("target") or {}
        out[task["task"]] = Symmetry(
            target_z=target.get("symmetry") == "z",
            source_z=(objects.get("source") or {}).get("symmetry") == "z",
            target_turn=target.get("task_symmetry") == "z",
        )
    return out


def read_dataset(folder: Path) -> list[Demo]:
    """Every episode of an exported native dataset; InputError names a missing or malformed file."""
    folder = Path(folder)
    meta_path, frames_path = folder / META_FILE, folder / FRAMES_FILE
    for path in (meta_path, frames_path):
        if not path.is_file():
            raise InputError(path, "not found: is this an exported dataset folder?")
    try:
        meta = json.loads(meta_path.read_text())
        descriptions = {t["task"]: t.get("description") or t["task"] for t in meta["tasks"]}
        columns = {k: np.asarray(v) for k, v in pq.read_table(frames_path).to_pydict().items()}
    except (ValueError, KeyError, TypeError, OSError) as exc:
        raise InputError(meta_path, f"unreadable dataset ({exc.__class__.__name__}: {exc})") from None
    needed = {"episode", "task", "is_keyframe", "end_state", "stage", *POSE_COLUMNS}
    missing = sorted(needed - set(columns))
    if missing:
        raise InputError(frames_path, f"missing columns {', '.join(missing)}")
    captures = {}
    if (folder / EPISODES_FILE).is_file():
        table = pq.read_table(folder / EPISODES_FILE, columns=["episode", "capture"]).to_pydict()
        captures = dict(zip(table["episode"], table["capture"], strict=True))
    demos = []
    for episode in np.unique(columns["episode"]):
        rows = {k: v[columns["episode"] == episode] for k, v in columns.items()}
        task = str(rows["task"][0])
        demos.append(
            Demo(
                task,
                descriptions.get(task, task),
                poses_from_columns(rows),
                rows["is_keyframe"].astype(bool),
                rows["end_state"].astype(bool),
                rows["stage"].astype(np.int64),
                name=f"{folder.name}/{int(episode)}",
                capture=captures.get(int(episode), ""),
            )
        )
    return demos


def dataset_hash(folders: list[Path]) -> str:
    """SHA-256 over the datasets' frame tables and metadata."""
    return sha256_text("".join(sha256_file(Path(f) / n) for f in folders for n in (FRAMES_FILE, META_FILE)))


@dataclass
class Normaliser:
    """Translations mapped to [-1, 1] from the dataset's range (with a margin); 6D rotation as is."""

    low: np.ndarray  # (3,)
    high: np.ndarray  # (3,)

    @classmethod
    def fit(cls, positions: np.ndarray, margin: float = 0.1, min_span: float = 0.02) -> Normaliser:
        """The range of positions (N, 3), widened by `margin` of itself (at least min_span)."""
        t = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        low, high = t.min(0), t.max(0)
        pad = np.maximum((high - low) * margin, (min_span - (high - low)).clip(0) / 2 + 1e-3)
        return cls(low - pad, high + pad)

    def encode(self, X: torch.Tensor) -> torch.Tensor:
        """Poses (…, 4, 4) → (…, 9)."""
        low, high = (torch.as_tensor(v, dtype=X.dtype) for v in (self.low, self.high))
        t = 2 * (X[..., :3, 3] - low) / (high - low) - 1
        return torch.cat([t, X[..., :3, 0], X[..., :3, 1]], dim=-1)

    def decode(self, v: torch.Tensor) -> torch.Tensor:
        """(…, 9) → poses (…, 4, 4), the rotation made orthonormal by Gram–Schmidt."""
        v = v.detach().double().numpy()
        X = np.zeros((*v.shape[:-1], 4, 4))
        X[..., :3, :3] = rotation_from_6d(v[..., 3:])
        X[..., :3, 3] = (v[..., :3] + 1) / 2 * (self.high - self.low) + self.low
        X[..., 3, 3] = 1.0
        return torch.from_numpy(X)

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normaliser:
        """From `to_dict`'s output."""
        return cls(np.array(d["low"]), np.array(d["high"]))


@dataclass
class Samples:
    """Training pairs: the observed poses and the next keyframes, with labels."""

    obs: np.ndarray  # (N, observed, 4, 4): the start (if observed), earlier keyframes, the current pose
    start: np.ndarray  # (N, 4, 4): the episode's first pose
    future: np.ndarray  # (N, H, 4, 4): the next H keyframes, the last repeated past the end
    end: np.ndarray  # (N,) float: end-state label of the current pose
    end_weight: np.ndarray  # (N,) float: 0 where the label is left undecided
    stage: np.ndarray  # (N,) int
    task: np.ndarray  # (N,) int: index into the task list

    def __len__(self) -> int:
        return len(self.end)


def end_labels(
    demo: Demo, within_m: float = 0.005, within_deg: float = 5.0, unsure: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """(T,) float labels and (T,) float weights. Labelled done: the dataset's end-state frames, and the
    frames after the last keyframe before them that are already at the end pose (within the
    tolerance). Only the release frame is labelled in the data, while the frames before it, at rest in
    the same place, look the same: left negative, they would teach the classifier that the end pose is
    a coin toss. Weighted 0: the frames of that last approach within `unsure` times the tolerance but
    not within it. One demo's pose there is another's end (the demos end a centimetre apart along the
    way in), and a rollout is not asked there, standing at a keyframe, not between them (training
    weighs them all the same in a task that ends where it began, whose start is near its end)."""
    end = demo.end_state.copy()
    weight = np.ones(len(end), np.float32)
    if not end.any():
        return end.astype(np.float32), weight
    first = int(np.argmax(end))
    earlier = demo.keyframes[demo.keyframes < first]
    start = int(earlier[-1]) if len(earlier) else 0
    X_end = demo.X_TS[first]
    distance_m = np.linalg.norm(demo.X_TS[:, :3, 3] - X_end[:3, 3], axis=1)
    distance_deg = np.degrees(rotation_distance(demo.X_TS[:, :3, :3], X_end[None, :3, :3]))
    near = (distance_m <= within_m) & (distance_deg <= within_deg)
    nearly = (distance_m <= unsure * within_m) & (distance_deg <= unsure * within_deg)
    end[start:] |= near[start:]
    undecided = np.zeros_like(end)
    undecided[start + 1 :] = (nearly & ~end)[start + 1 :]  # the keyframe itself stays a negative
    weight[undecided] = 0.0
    return end.astype(np.float32), weight


def make_samples(
    demos: list[Demo],
    tasks: list[str],
    horizon: int,
    n_obs: int,
    observe_start: bool = False,
    returns: dict[str, bool] | None = None,
) -> Samples:
    """One sample per frame, seen as at its nearest keyframe (in time): history = the episode's first
    frame (with observe_start), the n_obs − 1 keyframes before that keyframe and the frame itself; the
    targets = the H keyframes after it. At a keyframe this is exactly what a rollout sees.

    A frame just short of a keyframe is taken as at it, not as before it: its pose is all but the
    keyframe's, and were its next target that keyframe, the network would learn, at the keyframes
    where a rollout stands, the average of a step of nothing and a whole step, and creep. `returns`:
    whether each task ends where it began (see `end_labels`)."""
    parts: dict[str, list] = {k: [] for k in ("obs", "start", "future", "end", "end_weight", "stage", "task")}
    for demo in demos:
        keys = demo.keyframes
        frames = np.arange(len(demo.X_TS))
        later = np.searchsorted(keys, frames, side="left")  # the first keyframe at or after each frame
        earlier = np.clip(later - 1, 0, None)
        nearer_earlier = (frames - keys[earlier] < keys[later] - frames) & (later > 0)
        anchor = np.where(nearer_earlier, earlier, later)  # (T,) index into keys
        history = anchor[:, None] - np.arange(n_obs - 1, 0, -1)[None]  # (T, n_obs − 1)
        history_frames = keys[np.clip(history, 0, None)]
        history_frames[history < 0] = 0  # before the first keyframe: the start pose again
        obs_frames = np.concatenate([history_frames, frames[:, None]], axis=1)  # (T, n_obs)
        if observe_start:
            obs_frames = np.concatenate([np.zeros_like(frames)[:, None], obs_frames], axis=1)
        future_frames = keys[np.clip(anchor[:, None] + 1 + np.arange(horizon)[None], 0, len(keys) - 1)]
        parts["obs"].append(demo.X_TS[obs_frames])
        parts["start"].append(np.repeat(demo.X_TS[:1], len(frames), axis=0))
        parts["future"].append(demo.X_TS[future_frames])
        # A task that ends where it began (`returns`) is asked near its end pose at its start as well
        # (after the first step): nothing of its last approach is left undecided.
        labels, weights = end_labels(demo, unsure=1.0 if (returns or {}).get(demo.task) else 2.0)
        parts["end"].append(labels)
        parts["end_weight"].append(weights)
        parts["stage"].append(np.clip(demo.stage, 0, None))
        parts["task"].append(np.full(len(frames), tasks.index(demo.task)))
    return Samples(**{k: np.concatenate(v) for k, v in parts.items()})
