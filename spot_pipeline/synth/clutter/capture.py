"""One clutter capture: an arrangement seen from a view that shows it, rendered, with its ground truth
(gt/clutter.json, meshes) and a manifest whose box prompts point at the source and the target."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from spot_pipeline.synth.camera_paths import arkit_error
from spot_pipeline.synth.clutter.arrangement import (
    Arrangement,
    Library,
    Placement,
    arrange,
    contacts,
    posed_mesh,
    tilt_deg,
)
from spot_pipeline.synth.clutter.config import ClutterConfig
from spot_pipeline.synth.clutter.view import choose_view, mask_box
from spot_pipeline.synth.generate import CaptureMotion, SynthConfig, _table_pose, capture_path, render_capture
from spot_pipeline.synth.meshes import ObjectModel
from spot_pipeline.synth.render import DISTRACTOR, INSTANCE_NAMES, SOURCE, TARGET

CAPTURE_ID = "clutter_000"
MIN_VISIBLE = 0.25  # every object shows at least this share of itself in the chosen view
VIEW_TRIES = 5


def _roles(arrangement: Arrangement) -> tuple[Placement, Placement]:
    """Source and target: the source leans or lies if anything does (the hard case); the target is near it."""
    by_tag = {pl.tag: pl for pl in arrangement.placements}
    source = (
        by_tag.get("leaning") or by_tag.get("lying") or by_tag.get("stacked") or arrangement.placements[0]
    )
    names = {pl.name: pl for pl in arrangement.placements}
    target = names.get(source.on)
    if target is None:
        target = next(pl for pl in arrangement.placements if pl is not source)
    return source, target


def _instance_ids(arrangement: Arrangement) -> dict[int, Placement]:
    source, target = _roles(arrangement)
    others = [pl for pl in arrangement.placements if pl is not source and pl is not target]
    return {SOURCE: source, TARGET: target, **{DISTRACTOR + k: pl for k, pl in enumerate(others)}}


def _manifest(out: Path, source: ObjectModel, target: ObjectModel, boxes: dict[str, list[int]]) -> None:
    lines = [
        "task: clutter",
        f"description: find the {source.name} and the {target.name} on a cluttered table",
        "objects:",
    ]
    for role, model in (("source", source), ("target", target)):
        symmetry = ", symmetry: z" if model.symmetric_about_z else ""
        box = ", ".join(str(v) for v in boxes[model.name])
        lines.append(
            f"  {role}: {{name: {model.name}, mesh: meshes/{model.name}.ply, units: m, "
            f"prompt: {{box: [{box}]}}{symmetry}}}"
        )
    lines.append("demos: [demos/*]")
    (out / "spot.yaml").write_text("\n".join(lines) + "\n")


def generate_clutter(config: ClutterConfig, out: Path) -> dict:
    """Write a capture of a settled cluttered table, its ground truth and manifest; deterministic per seed."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    library = Library()
    times = np.arange(config.frame_count) / config.fps
    for variant in range(VIEW_TRIES):
        # An arrangement that hides an object from every side is drawn again.
        arrangement = arrange(config, library, variant)
        ids = _instance_ids(arrangement)
        rng = np.random.default_rng([config.seed, 2, variant])
        X_WTab = _table_pose(rng)
        objects = {
            inst: (pl.model, np.repeat((X_WTab @ pl.X_TabO)[None], len(times), axis=0))
            for inst, pl in ids.items()
        }
        first = {inst: (model, X[0]) for inst, (model, X) in objects.items()}
        X_WC, visible = choose_view(rng, times, X_WTab, first, config.fps, config.rgb_size)
        if visible >= MIN_VISIBLE:
            break
    else:
        raise RuntimeError(f"no view shows every object of the clutter (seed {config.seed})")
    synth = SynthConfig(
        task="clutter",
        demos=1,
        seed=config.seed,
        fmt=config.fmt,
        rgb_size=config.rgb_size,
        depth_size=config.depth_size,
        fps=config.fps,
        realism=config.realism,
        distractors=0,
    )
    motion = CaptureMotion(
        capture_id=CAPTURE_ID,
        kind="demo",
        times=times,
        X_WTab=X_WTab,
        X_WC=X_WC,
        X_WC_reported=arkit_error(rng, times, synth.drift_m, np.radians(synth.drift_deg)) @ X_WC,
        objects=objects,
        info={"scene": "clutter", "arrangement": "../clutter.json"},
    )
    path = capture_path(out, "demo", CAPTURE_ID, config.fmt)
    gt_dir = out / "gt" / path.name
    render_capture(synth, motion, path, gt_dir, np.random.default_rng([config.seed, 3]))
    boxes = _write_clutter_truth(out, gt_dir, arrangement, ids, visible)
    source, target = ids[SOURCE].model, ids[TARGET].model
    (out / "meshes").mkdir(exist_ok=True)
    for model in (source, target):
        model.mesh.export(out / "meshes" / f"{model.name}.ply")
    _manifest(out, source, target, boxes)
    return {
        "capture": str(path.relative_to(out)),
        "manifest": str(out / "spot.yaml"),
        "source": source.name,
        "target": target.name,
        "objects": {pl.name: pl.tag for pl in arrangement.placements},
        "settle_s": arrangement.settle_s,
        "attempts": arrangement.attempts,
    }


def _write_clutter_truth(out: Path, gt_dir: Path, arrangement, ids: dict[int, Placement], visible) -> dict:
    """gt/clutter.json and gt/meshes/: names, tags, contacts, meshes and frame-0 boxes; the boxes by name."""
    (out / "gt" / "meshes").mkdir(parents=True, exist_ok=True)
    mask = cv2.imread(str(gt_dir / "masks_rgb" / "000000.png"), cv2.IMREAD_UNCHANGED)
    touching = contacts(arrangement)
    entries, boxes = [], {}
    for inst, pl in ids.items():
        pl.model.mesh.export(out / "gt" / "meshes" / f"{pl.name}.ply")
        boxes[pl.name] = mask_box(mask == inst)
        entries.append(
            {
                "name": pl.name,
                "instance": inst,
                "role": INSTANCE_NAMES[inst],  # the key of its poses in poses.npz: X_WO_<role>
                "tag": pl.tag,
                "on": pl.on,
                "touches": touching[pl.name],
                "tilt_deg": round(tilt_deg(pl.X_TabO), 2),
                "base_height_m": round(float(posed_mesh(pl).bounds[0, 2]), 4),
                "X_TabO": pl.X_TabO.round(6).tolist(),
                "mesh": f"meshes/{pl.name}.ply",
                "box": boxes[pl.name],
                "pixels": int(np.count_nonzero(mask == inst)),
            }
        )
    truth = {
        "capture": gt_dir.name,
        "settle_s": round(arrangement.settle_s, 3),
        "attempts": arrangement.attempts,
        "least_visible_share": round(visible, 3),
        "box": "frame-0 RGB pixels [x0, y0, x1, y1], pixel edges, from masks_rgb/000000.png",
        "objects": entries,
    }
    (out / "gt" / "clutter.json").write_text(json.dumps(truth, indent=2))
    return boxes
