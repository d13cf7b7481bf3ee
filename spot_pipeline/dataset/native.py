"""The native dataset: `frames.parquet`, `episodes.parquet` and `dataset.json`, plain Parquet that
pandas, polars and DuckDB read without help."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from spot_pipeline.geometry import rotation_to_6d
from spot_pipeline.tracking.tracks import POSE_COLUMNS, poses_from_columns

SCHEMA_VERSION = "1.0"
FRAMES_FILE, EPISODES_FILE, META_FILE = "frames.parquet", "episodes.parquet", "dataset.json"
ROTATION_6D = tuple(f"r6_{i}" for i in range(6))

FRAME_COLUMNS: dict[str, tuple[pa.DataType, str]] = {
    "episode": (pa.int32(), "episode number in this dataset, from 0"),
    "frame": (pa.int32(), "frame index in the capture"),
    "timestamp": (pa.float64(), "seconds since the capture's first frame"),
    "task": (pa.string(), "task name"),
    "task_index": (pa.int32(), "index into dataset.json tasks"),
    "stage": (pa.int32(), "manipulation stage, from 0"),
    "is_keyframe": (pa.bool_(), "a keyframe by SPOT's rule"),
    "end_state": (pa.bool_(), "the task is done from here on (end-state label)"),
    **{c: (pa.float64(), "X_TS, source in target frame (m; quaternion scalar-last)") for c in POSE_COLUMNS},
    **{c: (pa.float64(), "X_TS rotation, 6D: first two columns of R") for c in ROTATION_6D},
    **{f"source_w{c}": (pa.float64(), "X_WS, source in world") for c in POSE_COLUMNS},
    **{
        f"target_w{c}": (pa.float64(), "X_WT, target in world (averaged while it stands still)")
        for c in POSE_COLUMNS
    },
    "confidence": (pa.float32(), "the lower of the two objects' tracking confidences"),
    "bridged": (pa.bool_(), "rejected as an outlier or lost, and interpolated"),
}
EPISODE_COLUMNS: dict[str, tuple[pa.DataType, str]] = {
    "episode": (pa.int32(), "episode number"),
    "capture": (pa.string(), "capture id (its file or folder name)"),
    "content_hash": (pa.string(), "SHA-256 of the capture's files"),
    "source_file": (pa.string(), "the capture, relative to the capture folder"),
    "task": (pa.string(), "task name"),
    "task_index": (pa.int32(), "index into dataset.json tasks"),
    "length": (pa.int32(), "frames of this episode in frames.parquet"),
    "capture_frames": (pa.int32(), "frames in the capture"),
    "grasp_frame": (pa.int32(), "first frame of the first manipulation"),
    "release_frame": (pa.int32(), "last frame of the last manipulation"),
    "stages": (pa.int32(), "manipulation stages"),
    "keyframes": (pa.int32(), "keyframes"),
    "fps": (pa.float64(), "frames per second of the capture"),
}


def schema(columns: dict[str, tuple[pa.DataType, str]]) -> pa.Schema:
    """The Arrow schema of a column table."""
    return pa.schema([(name, kind) for name, (kind, _) in columns.items()])


def episode_frames(
    trajectory: dict[str, np.ndarray], episode: int, task: str, task_index: int, keyframes_only: bool
) -> dict[str, np.ndarray]:
    """The frames.parquet rows of one episode from its trajectory.parquet columns: the frames inside a
    manipulation (or only its keyframes)."""
    keep = trajectory["stage"] >= 0
    if keyframes_only:
        keep &= trajectory["is_keyframe"]
    part = {k: v[keep] for k, v in trajectory.items()}
    n = int(keep.sum())
    rows = {
        "episode": np.full(n, episode),
        "frame": part["frame_index"],
        "timestamp": part["timestamp"],
        "task": np.full(n, task, object),
        "task_index": np.full(n, task_index),
        "stage": part["stage"],
        "is_keyframe": part["is_keyframe"],
        "end_state": part["end_state"],
    }
    rows.update({c: part[c] for c in POSE_COLUMNS})
    rows.update(zip(ROTATION_6D, rotation_to_6d(poses_from_columns(part)[:, :3, :3]).T, strict=True))
    for prefix in ("source_w", "target_w"):
        rows.update({prefix + c: part[prefix + c] for c in POSE_COLUMNS})
    rows.update(confidence=part["confidence"], bridged=part["bridged"])
    return rows


def table(rows: list[dict[str, np.ndarray]], columns: dict[str, tuple[pa.DataType, str]]) -> pa.Table:
    """One table from per-episode column dicts (an empty table with the schema when there are none)."""
    if not rows:
        return schema(columns).empty_table()
    return pa.table(
        {
            name: pa.array(np.concatenate([np.atleast_1d(r[name]) for r in rows]), kind)
            for name, (kind, _) in columns.items()
        }
    )


def write_native(out: Path, frames: pa.Table, episodes: pa.Table, meta: dict) -> None:
    """frames.parquet, episodes.parquet and dataset.json (meta plus the documented columns)."""
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(frames, out / FRAMES_FILE)
    pq.write_table(episodes, out / EPISODES_FILE)
    documented = {
        "schema_version": SCHEMA_VERSION,
        **meta,
        "files": {
            FRAMES_FILE: {
                name: {"type": str(kind), "meaning": text} for name, (kind, text) in FRAME_COLUMNS.items()
            },
            EPISODES_FILE: {
                name: {"type": str(kind), "meaning": text} for name, (kind, text) in EPISODE_COLUMNS.items()
            },
        },
    }
    (out / META_FILE).write_text(json.dumps(documented, indent=2))
