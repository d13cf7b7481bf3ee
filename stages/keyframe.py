"""Keyframe: SPOT's keyframes within each manipulation segment and the end-state labels, written with
the canonical trajectory as `trajectory.parquet`, with a plot per episode."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from spot_pipeline import viz
from spot_pipeline.tracking.tracks import poses_from_columns
from spot_pipeline.trajectory.canonical import tilt
from spot_pipeline.trajectory.keyframes import KeyframeConfig, end_state, keyframes
from spot_pipeline.trajectory.plots import plot_episode

NAME = "keyframe"
VERSION = "1"
SCOPE = "capture"
KINDS = ("demo",)
UPSTREAM = ("canonicalize",)
LIBRARIES = ("spot_pipeline.trajectory",)
TRAJECTORY_FILE = "trajectory.parquet"
PUBLISH = {TRAJECTORY_FILE: "{subject}/trajectory.parquet", "trajectory.png": "{subject}/trajectory.png"}


@dataclass
class Params(KeyframeConfig):
    """SPOT's keyframe rule (5 cm, 20°, stops and reversals) and how many last keyframes are the end."""


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Keyframes per manipulation segment; is_keyframe and end_state columns added to the trajectory."""
    canonical = inputs["canonicalize"]
    table = pq.read_table(canonical.file("canonical.parquet"))
    report = json.loads(canonical.file("segments.json").read_text())
    columns = {k: np.asarray(v) for k, v in table.to_pydict().items()}
    X_TS = poses_from_columns(columns)
    n, fps = len(X_TS), float(report["fps"])
    config = params  # the stage's parameters are the keyframe rule's
    is_key, is_end = np.zeros(n, bool), np.zeros(n, bool)
    for segment in report["segments"]:
        grasp, release = segment["grasp"], segment["release"]
        keys = grasp + keyframes(X_TS[grasp : release + 1], fps, config)
        is_key[keys] = True
        segment["keyframes"] = keys.tolist()
        ends = end_state(release + 1 - grasp, keys - grasp, config.end_state_keyframes)
        is_end[grasp : release + 1] = ends
        if segment is report["segments"][-1]:
            is_end[release + 1 :] = True  # after the last release the task stays done
    table = table.append_column("is_keyframe", pa.array(is_key)).append_column("end_state", pa.array(is_end))
    pq.write_table(table, out_dir / TRAJECTORY_FILE)
    (out_dir / "keyframes.json").write_text(json.dumps(report, indent=2))
    plot_episode(out_dir / "trajectory.png", columns["timestamp"], X_TS, is_key, columns["stage"], fps)
    _log(rec, columns, X_TS, is_key, is_end)


def _log(rec, columns: dict, X_TS: np.ndarray, is_key: np.ndarray, is_end: np.ndarray) -> None:
    """Keyframes as points on the trajectory in the target frame; tilt and end state over time."""
    viz.log_trajectory(rec, "target/trajectory", X_TS[:, :3, 3])
    viz.log_points(rec, "target/keyframes", X_TS[is_key, :3, 3], radius=0.004, static=True)
    tilt_deg = np.degrees(tilt(X_TS))
    for i, (frame, timestamp) in enumerate(zip(columns["frame_index"], columns["timestamp"], strict=True)):
        rec.set_frame(int(frame), float(timestamp))
        viz.log_scalar(rec, "series/tilt_deg", tilt_deg[i])
        viz.log_scalar(rec, "series/end_state", float(is_end[i]))
        if is_key[i]:
            viz.log_pose(rec, "target/keyframe", X_TS[i])
