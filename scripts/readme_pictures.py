"""The README's two pictures: a tracked demo and its exported trajectory.

    .venv/bin/python scripts/readme_pictures.py [FOLDER] [--capture demo_000] [--out docs/images]

Runs the pipeline over FOLDER (default: the bundled sample, data/sample) as far as the keyframes, then
writes `tracked_demo.png` (four frames of one demo with the tracked objects' rendered outlines: source
orange, target blue) and `trajectory.png` (the keyframe stage's plot of the same demo's trajectory).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline import runner
from spot_pipeline.capture import Capture
from spot_pipeline.tracking.tracks import read_tracks
from stages.track import load_masks

COLOURS = {"source": (40, 110, 255), "target": (255, 170, 40)}  # BGR: orange, blue
PANELS = 4


def tracked_strip(plan, capture_name: str) -> np.ndarray:
    """PANELS frames across the demo, each with the tracked objects' outlines (BGR, one row)."""
    capture = Capture(plan.cache.entry_dir("ingest", plan.node("ingest", capture_name).key) / "out")
    track_dir = plan.cache.entry_dir("track", plan.node("track", capture_name).key) / "out"
    roles = {role: track.object for role, track in read_tracks(track_dir / "tracks.parquet").items()}
    masks = {role: load_masks(track_dir / "masks" / f"{name}.npz") for role, name in roles.items()}
    picks = np.linspace(0, len(capture) - 1, PANELS + 2)[1:-1].round().astype(int)
    panels = []
    for index in picks:
        frame = capture.frame(int(index))
        image = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR)
        for role, mask in masks.items():
            outline = cv2.resize(mask[index].astype(np.uint8), image.shape[1::-1], cv2.INTER_NEAREST)
            contours, _ = cv2.findContours(outline, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(image, contours, -1, COLOURS[role], 2, cv2.LINE_AA)
        cv2.putText(
            image,
            f"t = {frame.timestamp - capture.frame(0).timestamp:.1f} s",
            (10, 28),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.8,
            (255, 255, 255),
            2,
            cv2.LINE_AA,
        )
        panels.append(image)
    return np.hstack(panels)


def main() -> None:
    """Run the pipeline to the keyframes and write the two pictures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, nargs="?", default=Path("data/sample"))
    parser.add_argument("--capture", default="demo_000")
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    args = parser.parse_args()
    plan = runner.make_plan(args.folder, until="keyframe")
    failed = [o for o in runner.run_plan(plan) if o.error is not None]
    if failed:
        raise SystemExit(f"{failed[0].stage}/{failed[0].subject}: {failed[0].error}")
    args.out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out / "tracked_demo.png"), tracked_strip(plan, args.capture))
    keyframe = plan.cache.entry_dir("keyframe", plan.node("keyframe", args.capture).key) / "out"
    shutil.copy(keyframe / "trajectory.png", args.out / "trajectory.png")
    print(args.out / "tracked_demo.png", args.out / "trajectory.png")


if __name__ == "__main__":
    main()
