"""Reading `tracks.parquet` (columns in docs/architecture.md) back into pose arrays, one track per role."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from spot_pipeline.geometry import pose_from_quat

POSE_COLUMNS = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")


@dataclass
class Track:
    """One object's track, in frame order."""

    object: str
    frame_index: np.ndarray  # (N,) int
    timestamp: np.ndarray  # (N,) s
    X_CO: np.ndarray  # (N, 4, 4)
    X_WO: np.ndarray  # (N, 4, 4)
    confidence: np.ndarray  # (N,)
    status: np.ndarray  # (N,) str: tracked, lost, reinit
    carried: np.ndarray  # (N,) bool: lost from view, the pose follows the hand that holds the object


def poses_from_columns(columns: dict, prefix: str = "") -> np.ndarray:
    """Poses (N, 4, 4) from the columns `<prefix>tx … <prefix>qw` of a table given as arrays."""
    t = np.stack([np.asarray(columns[prefix + c], np.float64) for c in POSE_COLUMNS[:3]], axis=1)
    q = np.stack([np.asarray(columns[prefix + c], np.float64) for c in POSE_COLUMNS[3:]], axis=1)
    return pose_from_quat(q, t)


def read_tracks(path: Path) -> dict[str, Track]:
    """The tracks of a capture by role (`source`, `target`)."""
    columns = {k: np.asarray(v) for k, v in pq.read_table(path).to_pydict().items()}
    out = {}
    for role in dict.fromkeys(columns["role"].tolist()):
        rows = np.nonzero(columns["role"] == role)[0]
        rows = rows[np.argsort(columns["frame_index"][rows], kind="stable")]
        part = {k: v[rows] for k, v in columns.items()}
        out[role] = Track(
            object=str(part["object"][0]),
            frame_index=part["frame_index"].astype(np.int64),
            timestamp=part["timestamp"].astype(np.float64),
            X_CO=poses_from_columns(part),
            X_WO=poses_from_columns(part, "w"),
            confidence=part["confidence"].astype(np.float64),
            status=part["status"].astype(str),
            carried=part["carried"].astype(bool) if "carried" in part else np.zeros(len(rows), bool),
        )
    return out
