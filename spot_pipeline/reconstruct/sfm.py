"""Camera poses for a scan that has none: structure from motion with pycolmap, scaled by the depth.

COLMAP's SIFT features, sequential plus exhaustive matching (a scan is a short video) and
incremental mapping, with the capture's own intrinsics held fixed, give poses up to scale. The
scale is the median ratio of the LiDAR depth to the SfM depth at every triangulated keypoint, a
robust estimate over thousands of points. Frames the mapper cannot register are dropped.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline import progress
from spot_pipeline.camera import scale_intrinsics
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, make_pose


def _pycolmap():
    import pycolmap  # heavy; only scans without poses need it

    pycolmap.logging.minloglevel = 2  # errors only: COLMAP narrates every step otherwise
    pycolmap.logging.stderrthreshold = 2
    return pycolmap


def estimate_poses(
    capture: Capture, upsample: int = 2, min_registered: float = 0.5
) -> tuple[np.ndarray, np.ndarray, dict]:
    """X_WC (N, 4, 4) in metres for the registered frames, a bool mask (N,) of them, and a report.

    The working images are small (LiDAR resolution); SIFT finds several times more features on
    them upsampled, with a lower contrast threshold.
    """
    pycolmap = _pycolmap()
    w, h = capture.size
    K = scale_intrinsics(capture.K[0], (w, h), (w * upsample, h * upsample))
    with tempfile.TemporaryDirectory(prefix="spot-sfm-") as tmp:
        root = Path(tmp)
        images = root / "images"
        images.mkdir()
        names = []
        for frame in progress.track(capture.frames(), total=len(capture), unit="frames", description="sfm"):
            name = f"{frame.index:06d}.png"
            big = cv2.resize(frame.rgb, (w * upsample, h * upsample), interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(images / name), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
            names.append(name)
        database = root / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        # COLMAP puts pixel centres at +0.5; ours are at integers.
        reader.camera_params = ",".join(str(v) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = 2
        extraction.sift.peak_threshold = 0.002
        pycolmap.extract_features(
            database,
            images,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
        pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
        options = pycolmap.IncrementalPipelineOptions()
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        options.random_seed = 0
        options.num_threads = 2
        models = pycolmap.incremental_mapping(database, images, root / "sparse", options=options)
    if not models:
        raise InputError(capture.root, "structure from motion registered no frames (too little texture?)")
    model = max(models.values(), key=lambda m: m.num_reg_images())
    index_of = {name: i for i, name in enumerate(names)}
    X_WC = np.tile(np.eye(4), (len(capture), 1, 1))
    registered = np.zeros(len(capture), bool)
    ratios = []
    for image in model.images.values():
        if not image.has_pose:
            continue
        i = index_of[image.name]
        pose = image.cam_from_world()
        X_CW = make_pose(pose.rotation.matrix(), pose.translation)
        X_WC[i] = invert(X_CW)
        registered[i] = True
        ratios.extend(_depth_ratios(model, image, X_CW, capture.frame(i).depth, upsample))
    if registered.mean() < min_registered:
        raise InputError(
            capture.root, f"structure from motion registered only {registered.sum()} of {len(capture)} frames"
        )
    if len(ratios) < 20:
        raise InputError(capture.root, "too few SfM points have a depth to fix the scale")
    scale = float(np.median(ratios))
    X_WC[:, :3, 3] *= scale
    report = {
        "method": "pycolmap SfM, scale from LiDAR depth",
        "registered": int(registered.sum()),
        "frames": len(capture),
        "scale": round(scale, 5),
        "scale_spread": round(float(np.subtract(*np.percentile(ratios, [75, 25])) / scale), 4),
        "points": int(model.num_points3D()),
    }
    return X_WC, registered, report


def _depth_ratios(model, image, X_CW: np.ndarray, depth: np.ndarray, upsample: int) -> list[float]:
    """Measured depth over SfM depth at the image's triangulated keypoints."""
    out = []
    h, w = depth.shape
    for point in image.points2D:
        if not point.has_point3D():
            continue
        u, v = np.round(np.asarray(point.xy) / upsample - 0.5).astype(int)  # COLMAP corner origin
        if not (0 <= u < w and 0 <= v < h) or depth[v, u] <= 0:
            continue
        p_C = X_CW[:3, :3] @ model.points3D[point.point3D_id].xyz + X_CW[:3, 3]
        if p_C[2] > 1e-6:
            out.append(float(depth[v, u] / p_C[2]))
    return out
