"""Decode every RGB and depth frame of a plain-folder capture and keep per-frame statistics."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline import progress

NAME = "decode"
VERSION = "1"
SCOPE = "capture"
READS_RAW = True


@dataclass
class Params:
    """Parameters of the decode workload."""

    blur: int = 5


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Blurred mean colour and median depth per frame."""
    folder = inputs.raw[0]
    stats = []
    for rgb_path in progress.track(sorted((folder / "rgb").glob("*.png")), unit="frames"):
        rgb = cv2.GaussianBlur(cv2.imread(str(rgb_path)), (params.blur, params.blur), 0)
        depth = cv2.imread(str(folder / "depth" / rgb_path.name), cv2.IMREAD_UNCHANGED)
        stats.append([*rgb.reshape(-1, 3).mean(0), float(np.median(depth))])
    np.save(out_dir / "stats.npy", np.array(stats))
