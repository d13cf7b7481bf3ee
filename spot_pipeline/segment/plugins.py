"""Detector plug-ins: any installed package can offer one under the entry-point group below.

A plug-in is a callable `detect(rgb, depth, K, objects) -> {role: result}` where `objects` maps
each role to `{"name": str, "mesh": trimesh.Trimesh}` and a result is `{"mask": (H, W) bool}` or
`{"box": [x0, y0, x1, y1]}` in the frame's pixels, with an optional `"confidence"`. A box is
turned into a mask by the prompted path, as if the user had drawn it (so e.g. YOLO-World boxes
work without SAM). Register one in the plug-in's pyproject.toml:

    [project.entry-points."spot_pipeline.detectors"]
    yolo-sam = "my_package.detect:detect"
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points

from spot_pipeline.errors import InputError

GROUP = "spot_pipeline.detectors"
BUILT_IN = ("auto", "prompt")


def load_detector(name: str, where) -> Callable:
    """The plug-in detector registered under `name`."""
    found = {e.name: e for e in entry_points(group=GROUP)}
    if name not in found:
        known = ", ".join([*BUILT_IN, *sorted(found)])
        raise InputError(where, f"segment.detector: unknown detector {name!r} (known: {known})")
    return found[name].load()
