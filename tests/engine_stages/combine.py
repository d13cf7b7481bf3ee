"""Capture-scope stage over demos reading its capture's frames and every object's size."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spot_pipeline import progress, viz

NAME = "combine"
VERSION = "1"
SCOPE = "capture"
UPSTREAM = ("frames", "size")
PUBLISH = {"combined.json": "{subject}/combined.json"}


@dataclass
class Params:
    """Parameters of the combine stage."""

    scale: float = 2.0
    sleep_s: float = 0.0  # lets tests kill the process while the stage runs


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Scaled frame means plus the sum of the object sizes."""
    means = np.load(inputs["frames"].file("means.npy"))
    sizes = {name: json.loads(a.file("size.json").read_text())["size"] for name, a in inputs["size"].items()}
    values = []
    for i, m in enumerate(progress.track(means, unit="frames")):
        time.sleep(params.sleep_s / max(len(means), 1))
        values.append(float(m) * params.scale + sum(sizes.values()))
        rec.set_frame(i)
        viz.log_scalar(rec, "value", values[-1])
    (out_dir / "partial.txt").write_text("written before the result")
    (out_dir / "combined.json").write_text(json.dumps({"values": values, "sizes": sizes}))
