"""What agreement an object reaches at its right pose in this capture, so that the tracker's thresholds
are shares of it rather than absolute numbers.

On a phone even the true pose of a scanned mesh agrees with the image less than an exact mesh does with
clean depth: the LiDAR's depth smoothed over the edges of a leafy plant leaves it a depth fit of about
0.8 in plain view, and colours with baked light under a drifting white balance agree at 0.1. Absolute
thresholds tuned on clean data then lose such an object as soon as a hand covers part of it, and never
take it back (its best fit stays below `recover`, every re-detection fails `min_colour`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

PLAIN_VIEW = 0.85  # an object with this much of it unhidden is in plain view: its fit is the reference
# A plain-view fit below this says the pose is wrong (a registration on the wrong face), not that the
# sensor is poor: the thresholds are not lowered further (a leafy plant on a phone reaches 0.8).
MIN_FIT = 0.7


@dataclass
class Reference:
    """The best depth fit and colour agreement the tracked object showed in plain view (1 until seen)."""

    fit: float = 1.0
    colour: float = 1.0
    seen: bool = False

    def note(self, fit: float, visible: float, colour: Callable[[], float]) -> None:
        """Take a tracked, judged pose's fit (and `colour()`, measured only then) when it is in plain
        view and the best so far: the best, not the mean, so a pose that drifts never lowers the bar."""
        if visible < PLAIN_VIEW or (self.seen and fit <= self.fit):
            return
        measured = min(colour(), 1.0)
        self.colour = measured if not self.seen else max(self.colour, measured)
        self.fit, self.seen = min(fit, 1.0), True

    def share(self, threshold: float, of: str = "fit") -> float:
        """A threshold set for a perfect match, as the same share of what this object reaches."""
        return threshold * (max(self.fit, MIN_FIT) if of == "fit" else self.colour)
