"""Capture-scope stage reading raw frames of a plain-folder capture: per-frame mean intensity."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline import progress, viz

NAME = "frames"
VERSION = "1"
SCOPE = "capture"
KINDS = ("demo", "scan")
READS_RAW = True
PUBLISH = {"means.json": "{subject}/means.json"}


@dataclass
class Params:
    """Parameters of the frames stage."""

    gain: float = 1.0


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Mean intensity of each RGB frame, times gain."""
    frames = sorted((inputs.raw[0] / "rgb").glob("*.png"))
    means = []
    for i, path in enumerate(progress.track(frames, unit="frames")):
        image = cv2.imread(str(path))
        means.append(float(image.mean()) * params.gain)
        rec.set_frame(i)
        viz.log_image(rec, "rgb", image[:, :, ::-1])
        viz.log_scalar(rec, "mean", means[-1])
    (out_dir / "means.json").write_text(json.dumps(means))
    np.save(out_dir / "means.npy", np.array(means))
