"""Segment: find the source and target objects in a demo's first frame; their masks and boxes."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from spot_pipeline import viz
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.reconstruct.isolate import scale_prompt
from spot_pipeline.segment.detect import Detection, detect_auto, detect_prompted
from spot_pipeline.segment.match import ObjectTemplate
from spot_pipeline.segment.plugins import load_detector
from spot_pipeline.segment.scene import mask_box

NAME = "segment"
VERSION = "1"
SCOPE = "capture"
KINDS = ("demo",)
UPSTREAM = ("ingest", "reconstruct")
LIBRARIES = ("spot_pipeline.segment", "spot_pipeline.render")
PUBLISH = {"masks": "{subject}/masks", "detections.json": "{subject}/detections.json"}


@dataclass
class Params:
    """Parameters of the segment stage."""

    detector: str = "auto"  # auto (prompts where given, the meshes elsewhere) | prompt | a plug-in's name
    frame: int = 0


def context(manifest, subject: str) -> dict:
    """Each role's object name and prompt (prompts are keyed: editing one reruns the stage)."""
    return {"objects": {role: {"name": o.name, "prompt": o.prompt} for role, o in manifest.objects.items()}}


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Detect each object in the chosen frame; write masks/<object>.png and detections.json."""
    capture = Capture(inputs["ingest"].path)
    if not 0 <= params.frame < len(capture):
        raise InputError(capture.root, f"segment.frame {params.frame} is outside the capture")
    frame = capture.frame(params.frame)
    objects = inputs.context["objects"]
    templates = {
        role: ObjectTemplate.from_mesh(
            spec["name"], trimesh.load(inputs["reconstruct"][spec["name"]].path / "mesh.ply")
        )
        for role, spec in objects.items()
    }
    where = inputs.subject
    prompts = {
        role: {kind: scale_prompt(values, capture) for kind, values in spec["prompt"].items()}
        for role, spec in objects.items()
        if spec["prompt"]
    }
    detections = _detect(params.detector, frame, templates, prompts, where)
    (out_dir / "masks").mkdir()
    report = {}
    for role, detection in detections.items():
        name = objects[role]["name"]
        cv2.imwrite(str(out_dir / "masks" / f"{name}.png"), detection.mask.astype(np.uint8) * 255)
        report[role] = {
            "object": name,
            "frame": params.frame,
            "box_xyxy": list(detection.box),
            "confidence": round(detection.confidence, 4),
            "method": detection.method,
            "pixels": int(detection.mask.sum()),
            "X_CO": None if detection.X_CO is None else detection.X_CO.tolist(),
        }
    (out_dir / "detections.json").write_text(json.dumps(report, indent=2))
    _log(rec, frame, detections, objects)


def _detect(detector: str, frame, templates: dict, prompts: dict, where) -> dict[str, Detection]:
    if detector == "prompt":
        missing = [role for role in templates if role not in prompts]
        if missing:
            raise InputError(
                where, f"segment.detector is prompt but objects.{missing[0]}.prompt is not given"
            )
    if detector in ("auto", "prompt"):
        found = {
            role: detect_prompted(frame.rgb, frame.depth, frame.K, prompts[role], templates[role], where)
            for role in templates
            if role in prompts
        }
        rest = {role: t for role, t in templates.items() if role not in prompts}
        if rest:
            found.update(detect_auto(frame.rgb, frame.depth, frame.K, rest, where))
        return found
    plugin = load_detector(detector, where)
    results = plugin(
        frame.rgb, frame.depth, frame.K, {r: {"name": t.name, "mesh": t.mesh} for r, t in templates.items()}
    )
    found = {}
    for role, template in templates.items():
        result = results.get(role)
        if result is None:
            raise InputError(where, f"detector {detector} found no {template.name}")
        if "mask" in result:
            mask = np.asarray(result["mask"], bool)
            found[role] = Detection(mask, mask_box(mask), float(result.get("confidence", 1.0)), detector)
        else:
            found[role] = detect_prompted(
                frame.rgb, frame.depth, frame.K, {"box": result["box"]}, template, where
            )
            found[role].method = detector
    return found


def _log(rec, frame, detections: dict[str, Detection], objects: dict) -> None:
    rec.set_frame(frame.index)
    viz.log_image(rec, "frame/rgb", frame.rgb)
    viz.log_depth(rec, "frame/depth", frame.depth)
    names = [objects[role]["name"] for role in detections]
    viz.log_boxes(rec, "frame/rgb/boxes", np.array([d.box for d in detections.values()], float), names)
    for label, (role, detection) in enumerate(detections.items(), start=1):
        viz.log_mask(rec, f"frame/rgb/masks/{objects[role]['name']}", detection.mask, label)
        viz.log_scalar(rec, f"confidence/{objects[role]['name']}", detection.confidence)
