"""Segment: first-frame masks against the synthetic ground truth; prompts, refusals, plug-ins."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from spot_pipeline import runner
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.metrics import mask_iou
from spot_pipeline.segment import plugins
from spot_pipeline.segment.detect import detect_auto, detect_prompted, redetect
from spot_pipeline.segment.match import ObjectTemplate, hue_sat_histogram
from spot_pipeline.synth.generate import SynthConfig, generate

SOURCE, TARGET, HAND = 2, 3, 4


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory) -> Path:
    """Two pour-water demos with the meshes given, ingested and segmented by the pipeline."""
    folder = tmp_path_factory.mktemp("segment")
    generate(
        SynthConfig(
            "pour-water", demos=2, seed=3, objects="mesh", fps=5.0, rgb_size=(320, 240), realism="none"
        ),
        folder,
    )
    outcomes = runner.run_plan(runner.make_plan(folder, until="segment"))
    assert all(o.error is None for o in outcomes), [str(o.error) for o in outcomes]
    return folder


def _truth(folder: Path, capture: str, frame: int) -> np.ndarray:
    return cv2.imread(str(folder / "gt" / capture / "masks" / f"{frame:06d}.png"), cv2.IMREAD_UNCHANGED)


def _frame(folder: Path, capture: str, index: int):
    plan = runner.make_plan(folder, until="ingest")
    node = next(n for n in plan.nodes if n.subject == capture)
    return Capture(plan.cache.entry_dir("ingest", node.key) / "out").frame(index)


def _templates(folder: Path) -> dict[str, ObjectTemplate]:
    names = json.loads((folder / "gt" / "demo_000" / "info.json").read_text())["objects"]
    return {
        r: ObjectTemplate.from_mesh(n, trimesh.load(folder / "gt" / "meshes" / f"{n}.ply"))
        for r, n in names.items()
    }


def test_pipeline_masks_match_ground_truth(demo_folder):
    ious = {}
    for capture in ("demo_000", "demo_001"):
        labels = _truth(demo_folder, capture, 0)
        out = demo_folder / "spot-out" / capture
        report = json.loads((out / "detections.json").read_text())
        for role, instance in (("source", SOURCE), ("target", TARGET)):
            name = report[role]["object"]
            mask = cv2.imread(str(out / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 0
            ious[capture, role] = mask_iou(mask, labels == instance)
            assert 0.5 < report[role]["confidence"] <= 1.0
    # The mean, as the benchmark reports it; a small mug seen from afar may lose a few edge pixels.
    assert np.mean(list(ious.values())) > 0.85 and min(ious.values()) > 0.8, ious


def test_prompt_and_auto_with_the_hand_touching(demo_folder):
    info = json.loads((demo_folder / "gt" / "demo_000" / "info.json").read_text())
    index = info["grasp_frame"] - 1
    labels = _truth(demo_folder, "demo_000", index)
    assert np.any(labels == HAND)
    frame, templates = _frame(demo_folder, "demo_000", index), _templates(demo_folder)
    v, u = np.nonzero(labels == SOURCE)
    box = {"box": [int(u.min()), int(v.min()), int(u.max()), int(v.max())]}
    prompted = detect_prompted(frame.rgb, frame.depth, frame.K, box, templates["source"], "demo_000")
    assert mask_iou(prompted.mask, labels == SOURCE) > 0.85
    assert not np.any(prompted.mask & (labels == HAND) & ~(labels == SOURCE)) or (
        np.sum(prompted.mask & (labels == HAND)) < 0.05 * prompted.mask.sum()
    )
    found = detect_auto(frame.rgb, frame.depth, frame.K, templates, "demo_000")
    assert mask_iou(found["source"].mask, labels == SOURCE) > 0.85
    assert mask_iou(found["target"].mask, labels == TARGET) > 0.85
    again = redetect(frame.rgb, frame.depth, frame.K, templates["target"])
    assert again is not None and mask_iou(again.mask, labels == TARGET) > 0.85


def test_an_object_that_is_not_there_is_refused_not_guessed(demo_folder):
    frame, templates = _frame(demo_folder, "demo_000", 0), _templates(demo_folder)
    twice = {"source": templates["source"], "target": templates["source"]}  # two kettles, one on the table
    with pytest.raises(InputError, match="give a prompt"):
        detect_auto(frame.rgb, frame.depth, frame.K, twice, "demo_000")


def test_plugin_detectors_are_found_by_entry_point(demo_folder, monkeypatch):
    labels = _truth(demo_folder, "demo_001", 0)

    def boxes(rgb, depth, K, objects):
        out = {}
        for role, instance in (("source", SOURCE), ("target", TARGET)):
            v, u = np.nonzero(labels == instance)
            out[role] = {"box": [int(u.min()), int(v.min()), int(u.max()), int(v.max())], "confidence": 0.7}
        return out

    class Entry:
        name = "boxes"

        def load(self):
            return boxes

    monkeypatch.setattr(plugins, "entry_points", lambda group: [Entry()])
    assert plugins.load_detector("boxes", "here") is boxes
    with pytest.raises(InputError, match="known: auto, prompt, boxes"):
        plugins.load_detector("missing", "here")
    outcomes = runner.run_plan(
        runner.make_plan(demo_folder, overrides={"segment": {"detector": "boxes"}}, until="segment")
    )
    assert all(o.error is None for o in outcomes), [str(o.error) for o in outcomes]
    report = json.loads((demo_folder / "spot-out" / "demo_001" / "detections.json").read_text())
    assert report["source"]["method"] == "boxes"


def test_a_small_colour_shift_keeps_most_of_the_histogram_overlap():
    """A white-balance drift moves an object's hue by a few degrees; across a bin edge the overlap must
    drop a little, not to nothing, and a different colour must still be far."""
    rng = np.random.default_rng(0)
    hue = rng.normal(74.0, 1.5, 2000)  # OpenCV hue (0–179), just below a bin edge
    sat = rng.normal(180.0, 5.0, 2000)
    seen = hue_sat_histogram(np.c_[hue, sat])
    shifted = hue_sat_histogram(np.c_[hue + 5.0, sat + 15.0])  # 10° of hue and 6% of saturation
    other = hue_sat_histogram(np.c_[hue + 45.0, sat])  # 90° away
    assert np.minimum(seen, shifted).sum() > 0.5
    assert np.minimum(seen, other).sum() < 0.05
