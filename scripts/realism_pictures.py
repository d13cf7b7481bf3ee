"""One frame of the same synthetic scene with `--realism none` and `--realism phone`, side by side.

    .venv/bin/python scripts/realism_pictures.py [--out docs/images] [--tasks mug-on-coaster,...]

Each row: the easy case's RGB and depth, then the phone's RGB and depth (depth coloured, black = none).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline.synth.generate import CaptureRenderer, SynthConfig, demo_motion
from spot_pipeline.synth.tasks import task_objects, task_spec


def _depth_image(depth: np.ndarray, size: tuple[int, int], far: float) -> np.ndarray:
    coloured = cv2.applyColorMap(np.clip(depth / far * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    coloured[depth == 0] = 0
    return cv2.resize(coloured, size, interpolation=cv2.INTER_NEAREST)


def scene_pair(task: str, seed: int, share: float) -> np.ndarray:
    """The frame at `share` of a demo, rendered without and with phone realism (BGR, one row)."""
    phone = SynthConfig(task, demos=1, seed=seed, objects="mesh", rgb_size=(512, 384), realism="phone")
    source, target = task_objects(task_spec(task))
    motion = demo_motion(phone, 0, source, target, np.random.default_rng(seed))
    frame = int(share * (len(motion.times) - 1))
    row = []
    for config in (replace(phone, realism="none"), phone):
        renderer = CaptureRenderer(config, motion, np.random.default_rng(seed + 1))
        rgb, depth, *_ = renderer.render(frame)
        far = float(np.percentile(depth[depth > 0], 95)) * 1.1
        row += [rgb[:, :, ::-1], _depth_image(depth, config.rgb_size, far)]
    return np.hstack(row)


def main() -> None:
    """Write one picture per task."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--tasks", default="mug-on-coaster,plate-into-oven")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--share", type=float, default=0.45, help="Where in the demo: 0 start … 1 end.")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for task in args.tasks.split(","):
        path = args.out / f"realism_{task.replace(':', '_').replace(',', '_')}.png"
        cv2.imwrite(str(path), scene_pair(task, args.seed, args.share))
        print(path)


if __name__ == "__main__":
    main()
