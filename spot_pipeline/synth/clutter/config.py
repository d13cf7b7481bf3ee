"""What `synth clutter` generates: the situations a scene must contain and the capture's settings."""

from __future__ import annotations

from dataclasses import dataclass

from spot_pipeline.synth.generate import FORMATS, REALISM
from spot_pipeline.synth.render import MAX_DISTRACTORS

ARRANGEMENTS = ("touching", "leaning", "stacked", "lying")
MAX_OBJECTS = 2 + MAX_DISTRACTORS  # instance ids: source, target and the distractor ids


@dataclass
class ClutterConfig:
    """What to generate: one capture of a cluttered table."""

    seed: int = 0
    objects: int = 5
    arrangements: tuple[str, ...] = ARRANGEMENTS  # situations the scene must contain
    fps: float = 30.0
    frames: int | None = None  # None: duration × fps
    duration: float = 5.0  # seconds
    rgb_size: tuple[int, int] = (512, 384)
    depth_size: tuple[int, int] = (256, 192)
    fmt: str = "stray"
    realism: str = "phone"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.arrangements) - set(ARRANGEMENTS))
        if unknown:
            raise ValueError(f"unknown arrangement {unknown[0]!r} (choose from {', '.join(ARRANGEMENTS)})")
        if self.fmt not in FORMATS:
            raise ValueError(f"unknown format {self.fmt!r} (choose from {', '.join(FORMATS)})")
        if self.realism not in REALISM:
            raise ValueError(f"unknown realism {self.realism!r} (choose from {', '.join(REALISM)})")
        need = minimum_objects(self.arrangements)
        if not need <= self.objects <= MAX_OBJECTS:
            raise ValueError(
                f"objects={self.objects}: the arrangements {', '.join(self.arrangements) or '(none)'} need "
                f"{need} to {MAX_OBJECTS} (the renderer has ids for {MAX_OBJECTS} objects)"
            )

    @property
    def frame_count(self) -> int:
        """Frames in the capture."""
        return self.frames if self.frames is not None else max(round(self.duration * self.fps), 2)


def minimum_objects(arrangements: tuple[str, ...]) -> int:
    """Objects needed for these situations, when a touching partner doubles as the stack's base."""
    wanted = set(arrangements)
    count = int(bool(wanted & {"touching", "leaning"}))  # the support
    count += len(wanted & {"touching", "leaning", "lying"}) + 2 * ("stacked" in wanted)
    count -= int({"touching", "stacked"} <= wanted)
    return max(count, 2)  # a source and a target
