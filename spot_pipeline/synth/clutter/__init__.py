"""`spot-pipeline synth clutter`: a cluttered static table, settled by pybullet, filmed by a held phone.

Objects touch, lean on one another, stand stacked and lie on their side. The arrangement is
simulated (convex-hull collision shapes, gravity, friction) until everything is at rest, checked
(nothing off the table, nothing through anything, every requested situation still there) and
rendered with the generator's machinery; the manifest points at two of the objects with box prompts.

Collision shapes are convex hulls for every object, concave ones included (mug, bowl, plate,
kettle). That is exact where it matters here: nothing is placed inside a cavity, and objects rest on
or slide against flat faces, where a hull touches where its mesh does (both have the same extreme
points). Contacts written to the ground truth are measured on the real meshes.

The package, by step: `config` (what to generate), `world` (the pybullet world), `arrangement`
(sampling, settling and checking an arrangement; contacts on the real meshes), `view` (the camera
path that shows every object) and `capture` (rendering, ground truth and manifest).
"""

from spot_pipeline.synth.clutter.arrangement import (
    Arrangement,
    Placement,
    arrange,
    contacts,
    mesh_gap,
    posed_mesh,
    tilt_deg,
    tipping_deg,
)
from spot_pipeline.synth.clutter.capture import CAPTURE_ID, generate_clutter
from spot_pipeline.synth.clutter.config import ARRANGEMENTS, MAX_OBJECTS, ClutterConfig, minimum_objects
from spot_pipeline.synth.clutter.view import choose_view, mask_box

__all__ = [
    "ARRANGEMENTS",
    "CAPTURE_ID",
    "MAX_OBJECTS",
    "Arrangement",
    "ClutterConfig",
    "Placement",
    "arrange",
    "choose_view",
    "contacts",
    "generate_clutter",
    "mask_box",
    "mesh_gap",
    "minimum_objects",
    "posed_mesh",
    "tilt_deg",
    "tipping_deg",
]
