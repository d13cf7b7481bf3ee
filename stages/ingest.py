"""Ingest: a Stray, Record3D, Polycam or plain-folder capture → one canonical capture."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline import progress, viz
from spot_pipeline.camera import backproject, parse_size, scale_intrinsics
from spot_pipeline.capture import CAPTURE_FILE, Capture, CaptureWriter, Frame
from spot_pipeline.errors import InputError
from spot_pipeline.formats import open_capture
from spot_pipeline.formats.base import BadFrame, RawFrame
from spot_pipeline.geometry import transform_points

NAME = "ingest"
VERSION = "1"
SCOPE = "capture"
KINDS = ("demo", "scan")
READS_RAW = True
LIBRARIES = ("spot_pipeline.formats", "spot_pipeline.capture", "spot_pipeline.camera")
PUBLISH = {CAPTURE_FILE: "{subject}/capture.json"}


@dataclass
class Params:
    """Parameters of the ingest stage."""

    resolution: str = "depth"  # working size: "depth", "rgb" or "WxH"
    min_confidence: int = 1  # depth below this confidence is dropped (0 keeps everything)
    skip_bad_frames: bool = False  # drop unusable frames (and list them) instead of failing
    chunk_frames: int = 32
    log_every: int = 10  # frames between the images logged to Rerun
    fused_frames: int = 4  # frames fused into the Rerun point cloud


def working_size(
    resolution: str, rgb_size: tuple[int, int], depth_size: tuple[int, int], where: Path
) -> tuple[int, int]:
    """The (W, H) all frames are registered to."""
    if resolution == "depth":
        return depth_size
    if resolution == "rgb":
        return rgb_size
    try:
        return parse_size(resolution)
    except ValueError:
        raise InputError(where, f"ingest.resolution {resolution!r}: expected depth, rgb or WxH") from None


def align(
    raw: RawFrame, index: int, size: tuple[int, int], rgb_size, depth_size, min_confidence: int
) -> tuple[Frame, np.ndarray, np.ndarray]:
    """Register RGB and depth at `size`: RGB area-resampled, depth and confidence nearest."""
    K_depth = scale_intrinsics(raw.K_rgb, rgb_size, depth_size)
    K = scale_intrinsics(raw.K_rgb, rgb_size, size)
    rgb = raw.rgb
    if size != rgb_size:
        shrink = size[0] < rgb_size[0]
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    confidence = raw.confidence if raw.confidence is not None else np.full(raw.depth.shape, 2, np.uint8)
    depth = np.where(confidence >= min_confidence, raw.depth, 0.0).astype(np.float32)
    if size != depth_size:
        # Nearest keeps edges sharp: no depth is invented between an object and the background.
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
        confidence = cv2.resize(confidence, size, interpolation=cv2.INTER_NEAREST_EXACT)
    frame = Frame(index, raw.index, raw.timestamp, np.ascontiguousarray(rgb), depth, confidence, K, raw.X_WC)
    return frame, raw.K_rgb, K_depth


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Read the capture frame by frame, register it, and write the canonical capture."""
    path = inputs.raw[0]
    source = open_capture(path)
    try:
        rgb_aspect = source.rgb_size[0] / source.rgb_size[1]
        depth_aspect = source.depth_size[0] / source.depth_size[1]
        if abs(rgb_aspect / depth_aspect - 1) > 0.01:
            raise InputError(
                path,
                f"RGB {source.rgb_size[0]}x{source.rgb_size[1]} and depth "
                f"{source.depth_size[0]}x{source.depth_size[1]} differ in aspect ratio; "
                "register depth to the RGB camera first",
            )
        size = working_size(params.resolution, source.rgb_size, source.depth_size, path)
        writer = CaptureWriter(out_dir, params.chunk_frames)
        dropped: list[dict] = []
        for raw in progress.track(source.frames(), total=len(source), unit="frames"):
            if isinstance(raw, BadFrame):
                if not params.skip_bad_frames:
                    raise raw.error
                dropped.append({"frame": raw.index, "problem": str(raw.error)})
                continue
            frame, K_rgb, K_depth = align(
                raw, len(writer), size, source.rgb_size, source.depth_size, params.min_confidence
            )
            writer.add(frame, K_rgb, K_depth)
            if len(writer) % params.log_every == 1 or params.log_every == 1:
                _log_frame(rec, frame)
    finally:
        source.close()
    if len(writer) == 0:
        raise InputError(path, "no usable frames")
    writer.close(
        {
            "format": source.format,
            "source": path.name,
            "size": list(size),
            "rgb_size": list(source.rgb_size),
            "depth_size": list(source.depth_size),
            "fps": source.fps,
            "has_poses": source.has_poses,
            "min_confidence": params.min_confidence,
            "source_frames": len(source),
            "dropped": dropped,
        }
    )
    if source.format == "stray" and getattr(source, "imu", None) is not None:
        np.save(out_dir / "imu.npy", source.imu)  # timestamp, acceleration (3), rotation rate (3)
    _log_summary(rec, Capture(out_dir), params.fused_frames)


def _log_frame(rec, frame: Frame) -> None:
    rec.set_frame(frame.index, frame.timestamp)
    h, w = frame.depth.shape
    viz.log_camera(rec, "world/camera", frame.K, w, h, frame.X_WC)
    viz.log_image(rec, "world/camera/rgb", frame.rgb)
    viz.log_depth(rec, "world/camera/depth", frame.depth)
    rec.log("confidence", viz.rr.SegmentationImage(frame.confidence))


def _log_summary(rec, capture: Capture, fused_frames: int) -> None:
    """Camera path and a point cloud fused from a few frames: do poses and depth agree?"""
    viz.log_trajectory(rec, "world/camera_path", capture.X_WC[:, :3, 3])
    picks = np.unique(np.linspace(0, len(capture) - 1, max(fused_frames, 1)).round().astype(int))
    points, colours = [], []
    rng = np.random.default_rng(0)
    for i in picks:
        frame = capture.frame(int(i))
        valid = frame.depth > 0
        p_W = transform_points(frame.X_WC, backproject(frame.K, frame.depth, valid))
        keep = rng.permutation(len(p_W))[:20000]
        points.append(p_W[keep])
        colours.append(frame.rgb[valid][keep])
    viz.log_points(
        rec, "world/fused", np.concatenate(points), np.concatenate(colours), radius=0.002, static=True
    )
    dropped = capture.meta["dropped"]
    viz.log_text(
        rec,
        "summary",
        f"{len(capture)} frames at {capture.size[0]}x{capture.size[1]}, {len(dropped)} dropped",
    )
