"""Engine benchmark: cold run, warm run (nothing to do) and a one-parameter rerun."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from spot_pipeline import runner
from spot_pipeline.synth.writers.folder import FolderWriter

WORKLOAD = ["spot_pipeline.bench.workload.decode", "spot_pipeline.bench.workload.summarise"]


def write_random_capture(path: Path, frames: int, size: tuple[int, int], seed: int) -> Path:
    """A plain-folder capture of random RGB and depth (0.2–2 m), static camera: engine workload."""
    rng = np.random.default_rng(seed)
    w, h = size
    writer = FolderWriter(path, 30.0, size, size)
    K = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], float)
    for i in range(frames):
        writer.add_frame(
            i,
            i / 30.0,
            rng.integers(0, 255, (h, w, 3), np.uint8),
            rng.uniform(0.2, 2.0, (h, w)),
            None,
            K,
            np.eye(4),
        )
    writer.close()
    return path


def make_folder(root: Path, demos: int, frames: int, size: tuple[int, int]) -> Path:
    """A capture folder of plain-folder demos with random frames and two given meshes."""
    for d in range(demos):
        write_random_capture(root / f"demo_{d:03d}", frames, size, seed=d)
    (root / "meshes").mkdir()
    trimesh.creation.box((0.1, 0.1, 0.1)).export(root / "meshes" / "a.ply")
    trimesh.creation.cylinder(0.05, 0.1).export(root / "meshes" / "b.ply")
    (root / "spot.yaml").write_text(
        "task: bench\nobjects:\n  source: {name: a, mesh: meshes/a.ply}\n"
        "  target: {name: b, mesh: meshes/b.ply}\n"
    )
    return root


def _timed_run(folder: Path, **kw) -> tuple[float, dict[str, int]]:
    start = time.perf_counter()
    plan = runner.make_plan(folder, stages=WORKLOAD, overrides=kw.get("overrides"))
    outcomes = runner.run_plan(plan)
    elapsed = time.perf_counter() - start
    return elapsed, {s: sum(o.status == s for o in outcomes) for s in ("computed", "cached")}


def bench_cache(demos: int = 4, frames: int = 60, size: tuple[int, int] = (256, 192)) -> dict:
    """Times of a cold run, a warm run and a rerun after changing one downstream parameter."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_folder(Path(tmp) / "bench", demos, frames, size)
        cold_s, cold = _timed_run(folder)
        warm_s, warm = _timed_run(folder)
        param_s, param = _timed_run(folder, overrides={"summarise": {"quantile": 0.9}})
    return {
        "benchmark": "cache",
        "demos": demos,
        "frames_per_demo": frames,
        "frame_size": list(size),
        "cold_run_s": round(cold_s, 3),
        "cold": cold,
        "warm_run_s": round(warm_s, 3),
        "warm": warm,
        "warm_over_cold": round(warm_s / cold_s, 4),
        "param_change_run_s": round(param_s, 3),
        "param_change": param,
    }
