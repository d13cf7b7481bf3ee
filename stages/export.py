"""Export: every demo's trajectory into one dataset — native Parquet, and the LeRobot v3.0 layout on
request — with an overview plot."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from spot_pipeline import viz
from spot_pipeline.capture import Capture
from spot_pipeline.dataset.lerobot import Episode, write_lerobot
from spot_pipeline.dataset.native import (
    EPISODE_COLUMNS,
    FRAME_COLUMNS,
    ROTATION_6D,
    episode_frames,
    table,
    write_native,
)
from spot_pipeline.errors import InputError
from spot_pipeline.tracking.tracks import poses_from_columns
from spot_pipeline.trajectory.plots import plot_dataset

NAME = "export"
VERSION = "3"
SCOPE = "dataset"
UPSTREAM = ("ingest", "reconstruct", "track", "canonicalize", "keyframe")
LIBRARIES = ("spot_pipeline.dataset", "spot_pipeline.trajectory.plots")
PUBLISH = {"dataset": "dataset"}
FORMATS = ("native", "lerobot")
STATE_NAMES = ["tx", "ty", "tz", *ROTATION_6D]


@dataclass
class Params:
    """Which layout to write besides the native one, and whether to keep only keyframes."""

    format: str = "native"  # native | lerobot (the LeRobot layout goes to dataset/lerobot/)
    keyframes_only: bool = False


def context(manifest, subject: str) -> dict:
    """The task, its description, and where each demo capture lies in the folder."""
    demos = {c.id: c.path for c in manifest.captures.values() if c.kind == "demo"}
    return {
        "task": manifest.task,
        "description": manifest.description,
        "captures": {cid: str(path.relative_to(manifest.folder)) for cid, path in sorted(demos.items())},
        "objects": {
            role: {
                "name": spec.name,
                "symmetry": spec.symmetry,
                **({"task_symmetry": spec.task_symmetry} if spec.task_symmetry else {}),
            }
            for role, spec in manifest.objects.items()
        },
    }


def _copy_meshes(inputs, out: Path) -> dict:
    """Each object's mesh into dataset/meshes/, so a dataset (and a model trained on it) can be simulated
    without the capture folder; the task's objects with the meshes' relative paths."""
    objects = {role: dict(spec) for role, spec in inputs.context.get("objects", {}).items()}
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    for spec in objects.values():
        if spec["name"] in inputs["reconstruct"]:
            relative = f"meshes/{spec['name']}.ply"
            shutil.copyfile(inputs["reconstruct"][spec["name"]].path / "mesh.ply", out / relative)
            spec["mesh"] = relative
    return objects


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Gather every demo's in-manipulation frames into the frames and episodes tables."""
    if params.format not in FORMATS:
        raise InputError(None, f"export.format {params.format!r} is not one of {', '.join(FORMATS)}")
    task, description = inputs.context["task"], inputs.context["description"]
    frames, episodes, lerobot, overview, skipped, keys = [], [], [], [], [], {}
    fps_all = []
    for capture_id in sorted(inputs["keyframe"]):
        artifact = inputs["keyframe"][capture_id]
        trajectory = {
            k: np.asarray(v)
            for k, v in pq.read_table(artifact.file("trajectory.parquet")).to_pydict().items()
        }
        report = json.loads(artifact.file("keyframes.json").read_text())
        keys[capture_id] = {
            stage: inputs[stage][capture_id].key for stage in ("ingest", "track", "canonicalize", "keyframe")
        }
        if not report["segments"]:
            skipped.append(
                {"capture": capture_id, "reason": "no manipulation found (the source never moved)"}
            )
            continue
        episode = len(episodes)
        rows = episode_frames(trajectory, episode, task, 0, params.keyframes_only)
        frames.append(rows)
        ingest = inputs["ingest"][capture_id]
        fps = round(float(Capture(ingest.path).meta.get("fps") or report["fps"]), 3)
        fps_all.append(fps)
        segments = report["segments"]
        episodes.append(
            {
                "episode": episode,
                "capture": capture_id,
                "content_hash": next(iter(ingest.raw.values()), ""),
                "source_file": inputs.context["captures"].get(capture_id, capture_id),
                "task": task,
                "task_index": 0,
                "length": len(rows["frame"]),
                "capture_frames": len(trajectory["frame_index"]),
                "grasp_frame": segments[0]["grasp"],
                "release_frame": segments[-1]["release"],
                "stages": len(segments),
                "keyframes": int(trajectory["is_keyframe"].sum()),
                "fps": fps,
            }
        )
        inside = trajectory["stage"] >= 0
        X_TS = poses_from_columns({k: v[inside] for k, v in trajectory.items()})
        overview.append((capture_id, X_TS, trajectory["is_keyframe"][inside]))
        lerobot.append(_lerobot_episode(rows, description))
    if not episodes:
        raise InputError(None, "export: no demo has a manipulation to export")
    out = out_dir / "dataset"
    objects = _copy_meshes(inputs, out)
    fps = round(float(np.median(fps_all)), 3)  # timestamps give 14.9999 for a 15 fps video
    meta = {
        "units": {"length": "m", "time": "s", "angle": "rad", "quaternion": "qx, qy, qz, qw (scalar last)"},
        "frames": {
            "pose": "X_TS: the source object's frame in the target object's frame (maps source to target)",
            "world": "the capture's world frame (ARKit: gravity-aligned, +Y up); cameras have OpenCV axes",
            "objects": "each object's frame is its mesh file's own frame",
        },
        "fps": fps,
        "tasks": [
            {
                "task_index": 0,
                "task": task,
                "description": description,
                "objects": objects,
            }
        ],
        "episodes": len(episodes),
        "frames_total": int(sum(len(r["frame"]) for r in frames)),
        "keyframes_only": params.keyframes_only,
        "skipped": skipped,
        "cache_keys": keys,
    }
    write_native(out, table(frames, FRAME_COLUMNS), table(episodes, EPISODE_COLUMNS), meta)
    if params.format == "lerobot":
        write_lerobot(out / "lerobot", lerobot, _lerobot_features(), round(fps))
    plot_dataset(out / "dataset.png", overview)
    for name, X_TS, is_key in overview:
        viz.log_trajectory(rec, f"dataset/{name}", X_TS[:, :3, 3])
        viz.log_points(rec, f"dataset/{name}/keyframes", X_TS[is_key, :3, 3], radius=0.003, static=True)
    viz.log_text(
        rec, "summary", f"{len(episodes)} episodes, {meta['frames_total']} frames, {len(skipped)} skipped"
    )


def _lerobot_episode(rows: dict[str, np.ndarray], description: str) -> Episode:
    """observation.state = the current source-in-target pose, action = the pose at the next keyframe."""
    state = np.stack([rows[c] for c in STATE_NAMES], axis=1).astype(np.float32)  # (T, 9)
    keys = np.nonzero(rows["is_keyframe"])[0]
    following = np.searchsorted(keys, np.arange(len(state)), side="right")
    action = state[keys[np.minimum(following, len(keys) - 1)]] if len(keys) else state
    return Episode(
        description,
        {
            "observation.state": state,
            "action": action,
            "observation.end_state": rows["end_state"].astype(bool),
            "observation.stage": rows["stage"].astype(np.int64),
            "observation.confidence": rows["confidence"].astype(np.float32),
        },
    )


def _lerobot_features() -> dict[str, dict]:
    pose = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES}
    return {
        "observation.state": pose,
        "action": pose,
        "observation.end_state": {"dtype": "bool", "shape": [1], "names": None},
        "observation.stage": {"dtype": "int64", "shape": [1], "names": None},
        "observation.confidence": {"dtype": "float32", "shape": [1], "names": None},
    }
