"""Rerun helpers with the project's conventions: OpenCV cameras in an ARKit (+Y up) world."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

APPLICATION_ID = "spot-pipeline"
# One recording id for every stage run, so that recordings of one folder merge into one view.
RECORDING_ID = "spot-pipeline"


class StageRecording:
    """A Rerun recording stream that writes under `/<root>/…` (root = subject/stage)."""

    def __init__(self, stream: rr.RecordingStream, root: str) -> None:
        self.stream = stream
        self.root = "/" + root.strip("/")

    def path(self, entity: str) -> str:
        """Full entity path of a path relative to this recording's root."""
        return f"{self.root}/{entity.strip('/')}" if entity.strip("/") else self.root

    def log(self, entity: str, archetype, static: bool = False) -> None:
        """Log one archetype at a path relative to the root."""
        self.stream.log(self.path(entity), archetype, static=static)

    def set_frame(self, frame: int, timestamp: float | None = None) -> None:
        """Set the `frame` timeline (and `time` in seconds when known) for what follows."""
        self.stream.set_time("frame", sequence=int(frame))
        if timestamp is not None:
            self.stream.set_time("time", duration=float(timestamp))

    def close(self) -> None:
        """Flush everything to the sink and detach it."""
        self.stream.flush()
        self.stream.disconnect()


def open_recording(path: Path | None, root: str) -> StageRecording:
    """A recording saved to `path` (or kept in memory and dropped when path is None)."""
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=RECORDING_ID, send_properties=False)
    stream.set_log_time_enabled(False)  # wall-clock time would make recordings differ per run
    if path is not None:
        stream.save(str(path))
    else:
        stream.memory_recording()
    rec = StageRecording(stream, root)
    rec.log("", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
    return rec


def log_pose(rec: StageRecording, entity: str, X: np.ndarray, static: bool = False) -> None:
    """Log pose X (4×4, child in parent) as the transform of `entity` relative to its parent."""
    X = np.asarray(X, dtype=np.float64)
    rec.log(entity, rr.Transform3D(translation=X[:3, 3], mat3x3=X[:3, :3]), static=static)


def log_camera(
    rec: StageRecording,
    entity: str,
    K: np.ndarray,
    width: int,
    height: int,
    X_WC: np.ndarray | None = None,
    static: bool = False,
) -> None:
    """Log a pinhole camera with OpenCV axes, and its camera-to-world pose when given."""
    if X_WC is not None:
        log_pose(rec, entity, X_WC, static=static)
    rec.log(
        entity,
        rr.Pinhole(
            image_from_camera=np.asarray(K, dtype=np.float64),
            resolution=[int(width), int(height)],
            camera_xyz=rr.ViewCoordinates.RDF,
        ),
        static=static,
    )


def log_image(rec: StageRecording, entity: str, rgb: np.ndarray, jpeg_quality: int | None = 85) -> None:
    """Log an RGB image (H, W, 3) uint8, JPEG-compressed by default to keep recordings small."""
    image = rr.Image(np.ascontiguousarray(rgb))
    rec.log(entity, image.compress(jpeg_quality) if jpeg_quality else image)


def log_depth(rec: StageRecording, entity: str, depth_m: np.ndarray) -> None:
    """Log a metric depth map (H, W) in metres (0 = invalid)."""
    rec.log(entity, rr.DepthImage(np.asarray(depth_m, dtype=np.float32), meter=1.0))


def log_mask(rec: StageRecording, entity: str, mask: np.ndarray, label: int = 1) -> None:
    """Log a boolean mask (H, W) as a segmentation image with class id `label`."""
    rec.log(entity, rr.SegmentationImage(np.asarray(mask, dtype=np.uint8) * np.uint8(label)))


def log_boxes(rec: StageRecording, entity: str, boxes_xyxy: np.ndarray, labels: list[str]) -> None:
    """Log 2D boxes (N, 4) as x0, y0, x1, y1 pixels with labels."""
    rec.log(
        entity,
        rr.Boxes2D(
            array=np.asarray(boxes_xyxy, dtype=np.float32).reshape(-1, 4),
            array_format=rr.Box2DFormat.XYXY,
            labels=labels,
        ),
    )


def log_mesh(
    rec: StageRecording,
    entity: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
    static: bool = True,
) -> None:
    """Log a triangle mesh (V, 3) / (F, 3) with optional per-vertex colours (V, 3|4) uint8."""
    rec.log(
        entity,
        rr.Mesh3D(
            vertex_positions=np.asarray(vertices, dtype=np.float32),
            triangle_indices=np.asarray(faces, dtype=np.uint32),
            vertex_colors=colors,
        ),
        static=static,
    )


def log_points(
    rec: StageRecording,
    entity: str,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    radius: float = 0.002,
    static: bool = False,
) -> None:
    """Log a 3D point cloud (N, 3) in metres."""
    rec.log(
        entity, rr.Points3D(np.asarray(points, dtype=np.float32), colors=colors, radii=radius), static=static
    )


def log_trajectory(rec: StageRecording, entity: str, positions: np.ndarray, static: bool = True) -> None:
    """Log a path through positions (N, 3) as a line strip."""
    rec.log(entity, rr.LineStrips3D([np.asarray(positions, dtype=np.float32)]), static=static)


def log_scalar(rec: StageRecording, entity: str, value: float) -> None:
    """Log one scalar sample on the current time."""
    rec.log(entity, rr.Scalars([float(value)]))


def log_text(rec: StageRecording, entity: str, text: str, static: bool = True) -> None:
    """Log a line of text (a summary, a warning) to the recording."""
    rec.log(entity, rr.TextLog(text), static=static)


def merge_recordings(paths: list[Path], out: Path | None = None, spawn: bool = False) -> int:
    """Merge stage recordings into one .rrd file and/or a spawned viewer; return chunk count."""
    from rerun.chunk import ChunkStore, RrdReader

    chunks = [c for p in paths for c in RrdReader(p).stream() if c.entity_path != "/__properties"]
    if out is not None:
        ChunkStore.from_chunks(chunks).write_rrd(
            out, application_id=APPLICATION_ID, recording_id=RECORDING_ID
        )
    if spawn:
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=RECORDING_ID)
        stream.spawn()
        stream.send_chunks(chunks)
        stream.flush()
    return len(chunks)
