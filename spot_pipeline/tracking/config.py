"""How an object is tracked: the tracker's settings, and the settings of each role (the source that the
hand carries, the target it is put on)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from spot_pipeline.tracking.carry import CarryConfig
from spot_pipeline.tracking.model import TrackedObject
from spot_pipeline.tracking.refine import RefineConfig
from spot_pipeline.tracking.register import RegisterConfig


@dataclass
class TrackConfig:
    """Per-frame refinement and the two thresholds on the render-and-compare confidence."""

    refine: RefineConfig = field(
        default_factory=lambda: RefineConfig(
            renders=2, iterations=3, window_px=(8, 6, 4, 2, 1, 1), max_points=250
        )
    )
    # lose, recover and min_colour are for a perfect match: the tracker scales them by the best fit (and
    # colour agreement) the object showed in plain view in the capture (reference.py).
    lose: float = 0.5  # confidence below this: the object is lost
    recover: float = 0.7  # confidence needed to take it back
    min_visible: float = 0.2  # share of the object's pixels that must be unoccluded to judge it
    velocity: float = 0.8  # share of the last frame's movement of the object's centre carried forward
    # ... once it moved farther than this: below, it is the estimate's jitter, and carried forward that
    # walks a coaster off along the table, where nothing in its depth holds it back.
    still_m: float = 0.002
    spin_velocity: float = 0.3  # the same for its rotation (kept low: momentum spins a hidden handle)
    # A refinement whose pose fits the depth worse than the object left where it was is not taken: the
    # silhouette pull it also follows can walk a partly hidden object off (a vase, its rim behind the
    # hand lowering a plant into it, drawn 3 cm down and away over 20 frames, each fitting worse), and
    # the velocity carried forward would keep it going.
    keep_better_fit: bool = True
    search_every: int = 2  # while lost, a wider search after this many frames, the wait growing (to 20)
    search_every_max: int = 20
    max_jump_m: float = 0.06  # re-detections must lie within this of where the object was last seen,
    lost_speed_m: float = 0.02  # plus this per frame it has been lost (0.6 m/s at 30 fps),
    max_reach_m: float = 0.4  # and never farther than this
    min_colour: float = 0.5  # colour agreement a re-detection needs
    # Depth alone cannot tell a coaster from the table top it lies on, and a refinement can slide it along
    # the table. With hold_colours, a tracked pose (or a search's find) must reach min_colour too, judged
    # when at least colour_visible of it is unhidden (an occluder's rim at its depth counts as seen).
    # For a flat object at rest: a carried one's colours change with motion blur, shading and the
    # fingers on it, and a searched-for pose costs a search.
    hold_colours: bool = False
    colour_visible: float = 0.5
    flat_tilt_deg: float = 5.0  # ... and the pose's z axis must stay this close to where it pointed
    spin_every: int = 10  # while tracked, turns about the near-symmetry axis are tried this often (0: never)
    carry: CarryConfig | None = field(default_factory=CarryConfig)  # None: a hidden object is just held
    register: RegisterConfig = field(default_factory=RegisterConfig)
    # Re-detections are registered on a coarser grid: the tracker refines what they find, and a lost
    # object may be searched for often.
    redetect: RegisterConfig = field(
        default_factory=lambda: RegisterConfig(subdivisions=1, in_plane=8, cells=32, refine_best=3)
    )


FLAT = 0.15  # an object this much thinner than it is wide lies flat: its depth is what it lies on


def for_role(config: TrackConfig, obj: TrackedObject, role: str) -> TrackConfig:
    """The config for an object of a role: the hand carries the source. The target it is put on stays
    put when that hand hides it (a coaster under the mug being set down, a mug under the pouring kettle,
    would otherwise leave with the hand); and where it is flat, its depth is the table's, so its colours
    must keep agreeing too (a coaster once slid 25 cm along the table at a depth confidence of 0.97),
    and it carries no momentum: on a table of its own colours nothing stops a flat object that a
    wrong step set moving (a coaster slid 16 cm after the mug was set on it)."""
    if role == "source":
        return config
    extents = obj.mesh.bounding_box_oriented.extents
    flat = bool(extents.min() < FLAT * extents.max())
    return dataclasses.replace(
        config, carry=None, hold_colours=flat, velocity=0.0 if flat else config.velocity
    )
