"""Reconstruct benchmark: task objects scanned, reconstructed and compared with the truth.

The objects: every procedural task's and the YCB objects of the track benchmark, scanned through
the phone (realism "phone": smoothed LiDAR edges, dark and shiny dropouts, video compression).
Scenarios: ARKit-like drift (4 mm / 0.25°), strong drift (5 mm / 1°) with and without pose
refinement, and scans without poses (structure from motion) in the plain folder format.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from spot_pipeline import runner
from spot_pipeline.bench.meshes import RECONSTRUCTION_HEADER, compare_reconstruction, reconstruction_cells
from spot_pipeline.bench.track import YCB_PAIRS
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.tasks import TASKS

SCENARIOS = {
    "arkit-drift": {"drift_m": 0.004, "drift_deg": 0.25},
    "strong-drift": {"drift_m": 0.005, "drift_deg": 1.0},
    "strong-drift-unrefined": {"drift_m": 0.005, "drift_deg": 1.0, "overrides": {"refine_poses": False}},
    "no-poses": {"drift_m": 0.0, "drift_deg": 0.0, "fmt": "folder", "tasks": ["mug-on-coaster"]},
}
REALISM = "phone"  # the scans as a phone records them (SynthConfig's default, stated here)


def bench_reconstruct(scan_frames: int = 60, seed: int = 0, scenarios: list[str] | None = None) -> dict:
    """Chamfer, size ratio, watertightness, seconds and peak memory per object and scenario."""
    results = []
    scenarios = scenarios or list(SCENARIOS)
    for scenario in scenarios:
        spec = dict(SCENARIOS[scenario])
        overrides = spec.pop("overrides", None)
        tasks = spec.pop("tasks", [*TASKS, *YCB_PAIRS])
        for task in tasks:
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp)
                config = SynthConfig(
                    task, demos=0, seed=seed, scan_frames=scan_frames, realism=REALISM, **spec
                )
                generate(config, folder)
                if spec.get("fmt") == "folder":
                    for poses in folder.glob("**/poses.txt"):
                        poses.unlink()
                for row in _reconstruct_all(folder, overrides):
                    results.append({"scenario": scenario, "task": task, **row})
    return {
        "benchmark": "reconstruct",
        "scan_frames": scan_frames,
        "realism": REALISM,
        "scenarios": {name: SCENARIOS[name] for name in scenarios},
        "objects": results,
    }


def _reconstruct_all(folder: Path, overrides: dict | None) -> list[dict]:
    plan = runner.make_plan(
        folder, overrides={"reconstruct": overrides} if overrides else None, until="reconstruct"
    )
    errors = {o.subject: str(o.error) for o in runner.run_plan(plan) if o.error is not None}
    rows = []
    for node in plan.nodes:
        if node.stage.name != "reconstruct":
            continue
        if not plan.cache.has("reconstruct", node.key):
            rows.append({"object": node.subject, "failed": errors.get(node.subject)})
            continue
        entry = plan.cache.entry_dir("reconstruct", node.key)
        rows.append(_compare(folder, node.subject, entry))
    return rows


def _compare(folder: Path, name: str, entry: Path) -> dict:
    record = json.loads((entry / "manifest.json").read_text())
    info = json.loads((entry / "out" / "object.json").read_text())
    return {
        **compare_reconstruction(folder, name, entry / "out"),
        "stage_s": record["wall_s"],
        "peak_rss_mb": record["peak_rss_mb"],
        "pose_refinement": info.get("pose_refinement"),
        "estimated_poses": info.get("estimated_poses"),
    }


def table(result: dict) -> str:
    """The benchmark's Markdown table: one row per scenario and object."""
    header = RECONSTRUCTION_HEADER.replace("| task |", "| scenario | task |") + " s | peak MB |"
    lines = [
        f"Scans of {result['scan_frames']} frames, realism {result['realism']}; completeness over the true"
        " surface the scan's cameras saw, and (whole) over all of it.",
        "",
        header,
        "|" + "---|" * (header.count("|") - 1),
    ]
    for r in result["objects"]:
        if r.get("failed") is not None or "chamfer_mm" not in r:
            lines.append(f"| {r['scenario']} | {r['task']} | {r['object']} | failed: {r.get('failed')} |")
            continue
        lines.append(
            f"| {r['scenario']} | {r['task']} | {reconstruction_cells(r)} | {r['stage_s']:.0f} | "
            f"{r['peak_rss_mb']:.0f} |"
        )
    return "\n".join(lines)
