"""Reconstruct benchmark: every task object scanned, reconstructed and compared with the truth."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from spot_pipeline import runner
from spot_pipeline.metrics import chamfer
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.tasks import TASKS


def bench_reconstruct(
    scan_frames: int = 60,
    seed: int = 0,
    drift_mm: float = 4.0,
    drift_deg: float = 0.25,
    overrides: dict | None = None,
) -> dict:
    """Chamfer, size ratio, watertightness, seconds and peak memory per object of every task."""
    results = []
    for task in TASKS:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            generate(
                SynthConfig(
                    task,
                    demos=0,
                    seed=seed,
                    scan_frames=scan_frames,
                    drift_m=drift_mm / 1000,
                    drift_deg=drift_deg,
                ),
                folder,
            )
            plan = runner.make_plan(
                folder, overrides={"reconstruct": overrides} if overrides else None, until="reconstruct"
            )
            errors = {o.subject: str(o.error) for o in runner.run_plan(plan) if o.error is not None}
            for node in plan.nodes:
                if node.stage.name != "reconstruct":
                    continue
                if not plan.cache.has("reconstruct", node.key):
                    results.append({"task": task, "object": node.subject, "failed": errors.get(node.subject)})
                    continue
                entry = plan.cache.entry_dir("reconstruct", node.key)
                record = json.loads((entry / "manifest.json").read_text())
                info = json.loads((entry / "out" / "object.json").read_text())
                mesh = trimesh.load(entry / "out" / "mesh.ply")
                truth = trimesh.load(folder / "gt" / "meshes" / f"{node.subject}.ply")
                X_WO_true = np.load(folder / "gt" / f"{node.subject}_scan" / "poses.npz")["X_WO_object"][0]
                mesh.apply_transform(np.linalg.inv(X_WO_true) @ np.array(info["X_WO"]))
                distance, accuracy, completeness = (1000 * v for v in chamfer(mesh, truth))
                results.append(
                    {
                        "task": task,
                        "object": node.subject,
                        "size_m": round(float(truth.extents.max()), 3),
                        "chamfer_mm": round(distance, 2),
                        "accuracy_mm": round(accuracy, 2),
                        "completeness_mm": round(completeness, 2),
                        "extent_ratio": [round(float(r), 3) for r in mesh.extents / truth.extents],
                        "watertight": bool(mesh.is_watertight),
                        "stage_s": record["wall_s"],
                        "peak_rss_mb": record["peak_rss_mb"],
                        "pose_refinement": info.get("pose_refinement"),
                    }
                )
    return {
        "benchmark": "reconstruct",
        "scan_frames": scan_frames,
        "drift_mm": drift_mm,
        "drift_deg": drift_deg,
        "objects": results,
    }
