"""Object-scope stage: an object's size from a given mesh file, or from its scan's frames."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

NAME = "size"
VERSION = "1"
SCOPE = "object"
UPSTREAM = ("frames",)
READS_RAW = True
PUBLISH = {"size.json": "sizes/{subject}.json"}


@dataclass
class Params:
    """Parameters of the size stage."""

    margin: float = 0.0


def context(manifest, subject: str) -> dict:
    """The object's role and units, which change the result."""
    spec = next(o for o in manifest.objects.values() if o.name == subject)
    return {"role": spec.role, "units": spec.units}


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Extent of the mesh's bounding box, or the scan's mean intensity as a stand-in size."""
    if inputs.raw:
        extent = trimesh.load(inputs.raw[0], force="mesh").extents.max()
    else:
        extent = float(np.load(inputs["frames"].file("means.npy")).mean())
    (out_dir / "size.json").write_text(json.dumps({"size": float(extent) + params.margin}))
