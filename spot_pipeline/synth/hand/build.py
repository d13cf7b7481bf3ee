"""The built hand: a hand shape for the seed, placed on the object, closed round it and meshed."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh

from spot_pipeline.synth.hand.mesh import assemble
from spot_pipeline.synth.hand.placement import Placement, Pose, choose_placement, place
from spot_pipeline.synth.hand.skeleton import HandShape, hand_shape
from spot_pipeline.synth.hand.surface import Surface


@dataclass
class HandModel:
    """The built hand: its mesh in H and where its parts are, for tests and ground truth."""

    mesh: trimesh.Trimesh
    shape: HandShape
    placement: Placement
    forearm_start: np.ndarray
    forearm_end: np.ndarray
    skin: np.ndarray  # (V,) bool: vertices coloured as skin (the rest is the sleeve)

    @property
    def tips(self) -> dict[str, np.ndarray]:
        """Fingertips (the far ends of the last phalanges' axes) by digit name."""
        return dict(zip(self.shape.names, self.placement.joints[:, -1], strict=True))


def build_hand(source: trimesh.Trimesh | None, X_SH: np.ndarray | None = None, seed: int = 0) -> HandModel:
    """The hand holding `source` (in its own frame S) at X_SH, in H; a relaxed free hand if source is None."""
    if source is not None and X_SH is None:
        raise ValueError("a hand holding a source needs its pose X_SH")
    rng = np.random.default_rng(seed)
    hand = hand_shape(rng)
    if source is None:
        surface = Surface(None)
        # Relaxed: each joint at half its natural curl, the palm where the old hand had it.
        hand = replace(hand, natural_deg=0.5 * hand.natural_deg)
        placement = place(surface, hand, [Pose(0.0)], fine=True)[0]
    else:
        in_hand = source.copy()
        in_hand.apply_transform(np.linalg.inv(np.asarray(X_SH, np.float64)))
        surface = Surface(in_hand)
        placement = choose_placement(surface, hand)
    mesh, skin, start, end = assemble(placement, hand, surface.exact, rng, seed)
    return HandModel(mesh, hand, placement, start, end, skin)


def grasp_hand_mesh(
    source: trimesh.Trimesh | None, X_SH: np.ndarray | None = None, seed: int = 0
) -> trimesh.Trimesh:
    """A skin-coloured hand and sleeved forearm in the hand frame H, wrapped round `source` held at X_SH."""
    return build_hand(source, X_SH, seed).mesh
