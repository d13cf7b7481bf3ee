"""The training benchmark's data: synthetic demos of the four tasks through the whole pipeline, once with
the render-and-compare tracker and once with the point-tracking baseline, exported as datasets."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from spot_pipeline import runner
from spot_pipeline.bench.track import generate_once, synth_config
from spot_pipeline.cache import OUTPUT_DIR
from spot_pipeline.synth.tasks import TASKS

TRACKERS = ("render-compare", "point-tracking")


@dataclass(frozen=True)
class BenchData:
    """Where one task's demos and exported datasets lie."""

    task: str
    folder: Path  # the synthetic capture folder, with gt/
    datasets: dict[str, Path]  # tracker → exported dataset folder (frames.parquet, …)


def build(
    workdir: Path,
    demos: int = 12,
    seed: int = 0,
    fps: float = 15.0,
    tasks=tuple(TASKS),
    trackers=TRACKERS,
    realism: str = "phone",
    meshes: str = "scan",
) -> list[BenchData]:
    """Generate each task's demos (once: a folder that exists is reused, with its cache) and export
    one dataset per tracker."""
    out = []
    for task in tasks:
        folder = Path(workdir) / task
        generate_once(synth_config(task, demos, seed, realism, meshes, fps=fps), folder)
        datasets = {}
        for tracker in trackers:
            plan = runner.make_plan(folder, overrides={"track": {"method": tracker}}, until="export")
            failed = [o for o in runner.run_plan(plan) if o.error is not None]
            if failed:
                raise RuntimeError(f"train benchmark data, {task}/{tracker}: {failed[0].error}")
            node = plan.node("export", "dataset")
            datasets[tracker] = plan.cache.entry_dir("export", node.key) / OUTPUT_DIR / "dataset"
        out.append(BenchData(task, folder, datasets))
    return out
