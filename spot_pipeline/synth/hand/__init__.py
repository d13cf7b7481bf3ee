"""A hand and forearm holding the source: the palm against it, fingers and thumb closed round it.

Everything is in the tasks' hand frame H: fingers along +x, origin 5 cm behind the grasp point, the
source at inv(X_SH). How the palm is turned about x (its normal) and where exactly it sits are not
given by the tasks, so placements are searched for the one whose digits wrap the object best
without entering it. Each digit closes the way a hand closes on a handle: joint by joint from the
knuckle out, every joint bends in the digit's plane (through its base, spanned by +x and the palm's
normal) until its phalanx touches the object's surface; the thumb bends the other way, opposing.

The package, by step: `skeleton` (the digits, the palm's axes and shape, closing digits on the
object), `surface` (signed distance to the object), `placement` (the palm placement search), `mesh`
(palm, phalanges and forearm as one coloured mesh) and `build` (all of it for a source and seed).
"""

from spot_pipeline.synth.hand.build import HandModel, build_hand, grasp_hand_mesh
from spot_pipeline.synth.hand.placement import Placement, Pose, choose_placement, place
from spot_pipeline.synth.hand.skeleton import HandShape, close_digits, hand_shape
from spot_pipeline.synth.hand.surface import Surface

__all__ = [
    "HandModel",
    "HandShape",
    "Placement",
    "Pose",
    "Surface",
    "build_hand",
    "choose_placement",
    "close_digits",
    "grasp_hand_mesh",
    "hand_shape",
    "place",
]
