"""Segment benchmark: frame-0 masks of synthetic demos against the true instance masks."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh

from spot_pipeline import runner
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.metrics import mask_iou
from spot_pipeline.segment.detect import detect_auto, detect_prompted
from spot_pipeline.segment.match import ObjectTemplate
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.tasks import TASKS

INSTANCE = {"source": 2, "target": 3}


def bench_segment(demos_per_task: int = 7, seed: int = 0) -> dict:
    """Mask IoU with prompts and automatic, right-object rate, refusals and milliseconds per frame.

    Each demo gives two first frames: frame 0 (objects at rest, no hand) and the frame before
    the grasp (the hand touching the source); so 4 tasks × demos × 2 frames in all.
    """
    rows = []
    for task in TASKS:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            generate(SynthConfig(task, demos=demos_per_task, seed=seed, objects="mesh", fps=6.0), folder)
            rows += _task_rows(folder, task)
    return {"benchmark": "segment", "frames": len(rows), **summarise(rows), "rows": rows}


def summarise(rows: list[dict]) -> dict:
    """Aggregate figures over frames."""
    auto = [r for r in rows if r["auto_error"] is None]
    iou = lambda key, sel: round(float(np.mean([r[key] for r in sel])), 4) if sel else None  # noqa: E731
    return {
        "prompt_mean_iou": iou("prompt_iou", rows),
        "auto_mean_iou": iou("auto_iou", auto),
        "auto_right_object_rate": round(float(np.mean([r["auto_right"] for r in auto])), 4) if auto else None,
        "auto_refused": len(rows) - len(auto),
        "auto_wrong_silent": sum(not r["auto_right"] for r in auto),
        "prompt_ms_per_frame": iou("prompt_ms", rows),
        "auto_ms_per_frame": iou("auto_ms", rows),
        "with_hand": sum(r["hand"] for r in rows),
    }


def _task_rows(folder: Path, task: str) -> list[dict]:
    plan = runner.make_plan(folder, until="ingest")
    runner.run_plan(plan)
    names = json.loads(
        (
            folder
            / "gt"
            / next(
                p.name
                for p in (folder / "gt").iterdir()
                if p.is_dir()
                and (p / "info.json").is_file()
                and json.loads((p / "info.json").read_text())["kind"] == "demo"
            )
            / "info.json"
        ).read_text()
    )["objects"]
    templates = {
        role: ObjectTemplate.from_mesh(name, trimesh.load(folder / "gt" / "meshes" / f"{name}.ply"))
        for role, name in names.items()
    }
    rows = []
    for node in plan.nodes:
        gt_dir = folder / "gt" / node.subject
        info = json.loads((gt_dir / "info.json").read_text())
        if info["kind"] != "demo":
            continue
        capture = Capture(plan.cache.entry_dir("ingest", node.key) / "out")
        for index in (0, max(info["grasp_frame"] - 1, 0)):
            frame = capture.frame(index)
            labels = cv2.imread(str(gt_dir / "masks" / f"{index:06d}.png"), cv2.IMREAD_UNCHANGED)
            rows.append(_frame_row(task, node.subject, index, frame, labels, templates))
    return rows


def _frame_row(task, capture_id, index, frame, labels, templates) -> dict:
    truth = {role: labels == INSTANCE[role] for role in templates}
    row = {"task": task, "capture": capture_id, "frame": index, "hand": bool(np.any(labels == 4))}
    start = time.perf_counter()
    ious = []
    for role, template in templates.items():
        v, u = np.nonzero(truth[role])
        prompt = {"box": [int(u.min()), int(v.min()), int(u.max()), int(v.max())]}
        detection = detect_prompted(frame.rgb, frame.depth, frame.K, prompt, template, capture_id)
        ious.append(mask_iou(detection.mask, truth[role]))
    row["prompt_ms"] = (time.perf_counter() - start) * 1000
    row["prompt_iou"] = float(np.mean(ious))
    start = time.perf_counter()
    try:
        found = detect_auto(frame.rgb, frame.depth, frame.K, templates, capture_id)
        row["auto_error"] = None
        scores = {role: mask_iou(d.mask, truth[role]) for role, d in found.items()}
        row["auto_iou"] = float(np.mean(list(scores.values())))
        # The right object: the detection overlaps its own object more than any other.
        row["auto_right"] = all(
            mask_iou(found[r].mask, truth[r])
            > max(mask_iou(found[r].mask, truth[o]) for o in templates if o != r)
            for r in templates
        )
    except InputError as error:
        row["auto_error"] = str(error)
    row["auto_ms"] = (time.perf_counter() - start) * 1000
    return row
