"""Canonicalize: the source's pose in the target's frame per frame, cleaned and smoothed, and the
manipulation segments (grasp → release)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import trimesh

from spot_pipeline import viz
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import pose_to_quat
from spot_pipeline.tracking.tracks import POSE_COLUMNS, Track, read_tracks
from spot_pipeline.trajectory.canonical import robust_target, source_in_target, tilt, turn_upright
from spot_pipeline.trajectory.filters import bridge, reject_outliers, savgol_se3, settle_carried
from spot_pipeline.trajectory.segments import SegmentConfig, find_segments

NAME = "canonicalize"
VERSION = "3"
SCOPE = "capture"
KINDS = ("demo",)
UPSTREAM = ("ingest", "reconstruct", "track")
LIBRARIES = ("spot_pipeline.trajectory", "spot_pipeline.tracking.tracks")
CANONICAL_FILE = "canonical.parquet"
SEGMENTS_FILE = "segments.json"


@dataclass
class Params:
    """Which frames to trust, how much to smooth, and when the target or the source moves."""

    min_confidence: float = 0.5  # frames tracked with less are rejected and bridged
    seen_confidence: float = 0.8  # a hidden object keeps the turn it was last seen with this confidence
    jump_m: float = 0.03  # a frame this far (or jump_deg) from its neighbours' median is a spike
    jump_deg: float = 15.0
    smooth_window: int = 9  # Savitzky–Golay window (frames) and polynomial order
    smooth_order: int = 2
    target_still_m: float = 0.015  # the target counts as standing still within this of its average
    target_still_deg: float = 5.0
    target_still_frames: int = 15
    move_m: float = SegmentConfig.move_m  # the source has surely moved this far (or move_deg) from rest
    move_deg: float = SegmentConfig.move_deg
    still_m_s: float = SegmentConfig.still_m_s  # slower than this it is at rest
    min_rest_s: float = SegmentConfig.min_rest_s  # a rest this long ends one manipulation stage
    upright_target: bool = True  # a target frame with z pointing down is taken as upside down


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Clean both tracks, fix the target frame, express the source in it and find the manipulations."""
    tracks_path = inputs["track"].file("tracks.parquet")
    tracks = read_tracks(tracks_path)
    if not {"source", "target"} <= set(tracks):
        raise InputError(tracks_path, "needs tracks of both a source and a target object")
    source, target = tracks["source"], tracks["target"]
    if not np.array_equal(source.frame_index, target.frame_index):
        raise InputError(tracks_path, "the source and target tracks cover different frames")
    fps = float(Capture(inputs["ingest"].path).meta.get("fps") or _fps(source.timestamp))
    good_s, good_t = _good(source, params), _good(target, params)
    X_WT, target_moving = robust_target(
        bridge(target.X_WO, good_t),
        good_t,
        params.target_still_m,
        np.radians(params.target_still_deg),
        params.target_still_frames,
    )
    flipped = False
    if params.upright_target:
        bounds = trimesh.load(inputs["reconstruct"][target.object].path / "mesh.ply", force="mesh").bounds
        X_WT, flipped = turn_upright(X_WT, (float(bounds[0, 2]), float(bounds[1, 2])))
    X_WS = bridge(
        settle_carried(source.X_WO, source.carried, source.confidence, params.seen_confidence), good_s
    )
    X_TS_raw = source_in_target(X_WT, source.X_WO)
    X_TS = savgol_se3(source_in_target(X_WT, X_WS), params.smooth_window, params.smooth_order)
    X_WS_smooth = savgol_se3(X_WS, params.smooth_window, params.smooth_order)
    config = SegmentConfig(params.move_m, params.move_deg, params.still_m_s, min_rest_s=params.min_rest_s)
    segments = find_segments(X_WS_smooth, X_TS, fps, config)
    stage = np.full(len(X_TS), -1, np.int32)
    for segment in segments:
        stage[segment.grasp : segment.release + 1] = segment.stage
    columns = {
        "frame_index": pa.array(source.frame_index, pa.int32()),
        "timestamp": pa.array(source.timestamp, pa.float64()),
        **_pose_columns("", X_TS),
        **_pose_columns("raw_", X_TS_raw),
        **_pose_columns("source_w", X_WS_smooth),
        **_pose_columns("target_w", X_WT),
        "confidence": pa.array(np.minimum(source.confidence, target.confidence), pa.float32()),
        "bridged": pa.array(~(good_s & good_t)),
        "target_moving": pa.array(target_moving),
        "stage": pa.array(stage, pa.int32()),
    }
    pq.write_table(pa.table(columns), out_dir / CANONICAL_FILE)
    report = {
        "fps": fps,
        "frames": len(X_TS),
        "objects": {"source": source.object, "target": target.object},
        "segments": [{"grasp": s.grasp, "release": s.release, "stage": s.stage} for s in segments],
        "rejected_frames": {"source": int((~good_s).sum()), "target": int((~good_t).sum())},
        "target_moving_frames": int(target_moving.sum()),
        "target_turned_upright": flipped,
    }
    (out_dir / SEGMENTS_FILE).write_text(json.dumps(report, indent=2))
    _log(rec, source.frame_index, source.timestamp, X_TS_raw, X_TS, X_WT, stage, good_s & good_t, report)


def _fps(timestamps: np.ndarray) -> float:
    steps = np.diff(timestamps)
    return float(1.0 / np.median(steps)) if len(steps) and np.median(steps) > 0 else 30.0


def _good(track: Track, params: Params) -> np.ndarray:
    # A carried frame is unseen, but its pose is the hand's that holds the object: trusted.
    return reject_outliers(
        track.X_WO,
        np.where(track.carried, 1.0, track.confidence),
        (track.status != "lost") | track.carried,
        params.min_confidence,
        params.jump_m,
        np.radians(params.jump_deg),
    )


def _pose_columns(prefix: str, X: np.ndarray) -> dict[str, pa.Array]:
    q, t = pose_to_quat(X)
    values = np.concatenate([t, q], axis=1)
    return {prefix + c: pa.array(values[:, i], pa.float64()) for i, c in enumerate(POSE_COLUMNS)}


def _log(rec, frames, timestamps, X_TS_raw, X_TS, X_WT, stage, good, report) -> None:
    """The raw and smoothed trajectory in the target frame, the target's pose, and per-frame series."""
    viz.log_trajectory(rec, "target/source_raw", X_TS_raw[:, :3, 3])
    viz.log_trajectory(rec, "target/source_smoothed", X_TS[:, :3, 3])
    summary = ", ".join(f"stage {s['stage']}: frames {s['grasp']}–{s['release']}" for s in report["segments"])
    viz.log_text(rec, "summary", f"{report['frames']} frames; {summary or 'no manipulation found'}")
    tilt_deg = np.degrees(tilt(X_TS))
    for i, (frame, timestamp) in enumerate(zip(frames, timestamps, strict=True)):
        rec.set_frame(int(frame), float(timestamp))
        viz.log_pose(rec, "target/source", X_TS[i])
        viz.log_pose(rec, "world/target", X_WT[i])
        viz.log_scalar(rec, "series/tilt_deg", tilt_deg[i])
        viz.log_scalar(rec, "series/stage", float(stage[i]))
        viz.log_scalar(rec, "series/bridged", float(not good[i]))
