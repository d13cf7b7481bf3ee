"""Ingest benchmark: frames per second and peak memory on long Stray Scanner captures."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from spot_pipeline import runner
from spot_pipeline.synth.generate import CaptureRenderer, SynthConfig, demo_motion
from spot_pipeline.synth.tasks import TASKS, task_objects
from spot_pipeline.synth.writers.stray import StrayWriter


def write_looped_capture(
    path: Path, frames: int, rgb_size: tuple[int, int], distinct: int = 12, seed: int = 0
) -> None:
    """A Stray capture of `frames` frames cycling through `distinct` rendered ones (fast to make)."""
    config = SynthConfig("mug-on-coaster", rgb_size=rgb_size, fps=30.0)
    source, target = task_objects(TASKS[config.task])
    rng = np.random.default_rng(seed)
    motion = demo_motion(config, 0, source, target, rng)
    renderer = CaptureRenderer(config, motion, rng)
    picks = np.linspace(0, len(motion.times) - 1, distinct).round().astype(int)
    rendered = [renderer.render(int(i))[:3] for i in picks]
    writer = StrayWriter(path, config.fps, config.rgb_size, config.depth_size)
    for k in range(frames):
        rgb, depth, confidence = rendered[k % distinct]
        writer.add_frame(
            k,
            100.0 + k / config.fps,
            rgb,
            depth,
            confidence,
            renderer.K_rgb,
            motion.X_WC_reported[picks[k % distinct]],
        )
    writer.close()


def _ingest(folder: Path) -> dict:
    """Run `spot-pipeline run --until ingest` in a fresh process; its own peak RSS is the memory."""
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "spot_pipeline", "run", str(folder), "--until", "ingest"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    # The child's own high-water mark (ru_maxrss of a child also counts the parent's pages at fork).
    peak_kb = 0
    while proc.poll() is None:
        try:
            status_text = Path(f"/proc/{proc.pid}/status").read_text()
            peak_kb = max(peak_kb, int(status_text.split("VmHWM:")[1].split()[0]))
        except (OSError, IndexError, ValueError):
            pass
        time.sleep(0.05)
    status = proc.returncode
    wall = time.perf_counter() - start
    if status != 0:
        raise RuntimeError(f"ingest failed: {proc.stderr.read().decode()}")
    plan = runner.make_plan(folder, until="ingest")
    key = plan.nodes[0].key
    record = plan.cache.read_manifest("ingest", key)
    out = plan.cache.entry_dir("ingest", key) / "out"
    frames = json.loads((out / "capture.json").read_text())["frames"]
    size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    return {
        "frames": frames,
        "stage_s": record["wall_s"],
        "process_s": round(wall, 2),
        "frames_per_s": round(frames / record["wall_s"], 1),
        "process_peak_rss_mb": round(peak_kb / 1024, 1),
        "artifact_mb": round(size_mb, 1),
    }


def bench_ingest(cases=((300, (1920, 1440)), (300, (640, 480)), (3000, (640, 480)))) -> dict:
    """Ingest each (frames, RGB size) case; the peak memory should not grow with length."""
    results = []
    for frames, size in cases:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            write_looped_capture(folder / "demos" / "demo_000", frames, size)
            (folder / "meshes").mkdir()
            source, target = task_objects(TASKS["mug-on-coaster"])
            source.mesh.export(folder / "meshes" / "mug.ply")
            target.mesh.export(folder / "meshes" / "coaster.ply")
            (folder / "spot.yaml").write_text(
                "task: bench\nobjects:\n  source: {name: mug, mesh: meshes/mug.ply}\n"
                "  target: {name: coaster, mesh: meshes/coaster.ply}\n"
            )
            results.append({"rgb_size": list(size), "depth_size": [256, 192], **_ingest(folder)})
    return {"benchmark": "ingest", "format": "stray", "cases": results}
