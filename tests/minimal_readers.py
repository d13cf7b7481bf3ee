"""Minimal readers of Stray Scanner and Record3D captures, written from the formats' descriptions
and independent of the project's ingest code, to check what the generator writes."""

from __future__ import annotations

import csv
import json
import zipfile
from pathlib import Path

import cv2
import lzfse
import numpy as np
from scipy.spatial.transform import Rotation


def _pose(q_xyzw, t) -> np.ndarray:
    X = np.eye(4)
    X[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    X[:3, 3] = t
    return X


def read_stray(path: Path) -> dict:
    """K of the RGB, poses X_WC (OpenCV axes) by frame, depth (m) and confidence readers."""
    K = np.loadtxt(path / "camera_matrix.csv", delimiter=",")
    with open(path / "odometry.csv") as f:
        rows = list(csv.reader(f, skipinitialspace=True))
    header, rows = rows[0], rows[1:]
    poses = {int(r[1]): _pose([float(v) for v in r[5:9]], [float(v) for v in r[2:5]]) for r in rows}
    video = cv2.VideoCapture(str(path / "rgb.mp4"))
    size = (int(video.get(cv2.CAP_PROP_FRAME_WIDTH)), int(video.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    ok, first = video.read()
    assert ok, f"{path}: rgb.mp4 has no frame"
    video.release()
    return {
        "header": header,
        "K": K,
        "poses": poses,
        "rgb_size": size,
        "first_rgb": first[:, :, ::-1],
        "timestamps": [float(r[0]) for r in rows],
        "depth": lambda i: cv2.imread(str(path / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED) / 1000.0,
        "confidence": lambda i: cv2.imread(str(path / "confidence" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED),
    }


def read_r3d(path: Path) -> dict:
    """The same from a Record3D file: column-major K, [qx qy qz qw tx ty tz] ARKit-axes poses."""
    z = zipfile.ZipFile(path)
    meta = json.loads(z.read("metadata"))
    K = np.array(meta["K"]).reshape(3, 3).T
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera (y up, z back) → OpenCV
    poses = {i: _pose(p[:4], p[4:]) @ flip for i, p in enumerate(meta["poses"])}
    dw, dh = meta["dw"], meta["dh"]

    def depth(i):
        return np.frombuffer(lzfse.decompress(z.read(f"rgbd/{i}.depth")), np.float32).reshape(dh, dw)

    def confidence(i):
        return np.frombuffer(lzfse.decompress(z.read(f"rgbd/{i}.conf")), np.uint8).reshape(dh, dw)

    first = cv2.imdecode(np.frombuffer(z.read("rgbd/0.jpg"), np.uint8), cv2.IMREAD_COLOR)
    return {
        "meta": meta,
        "K": K,
        "poses": poses,
        "rgb_size": (meta["w"], meta["h"]),
        "first_rgb": first[:, :, ::-1],
        "timestamps": meta["frameTimestamps"],
        "depth": depth,
        "confidence": confidence,
    }
