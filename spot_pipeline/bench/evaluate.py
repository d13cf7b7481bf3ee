"""The evaluation benchmark: per-task policies trained on the training benchmark's data (render-and-compare
tracks, and point-tracking tracks for the baseline), run in closed loop in both modes, with the slip and
the open-loop replay baseline, on the same scenes."""

from __future__ import annotations

import json
import time
from pathlib import Path

from spot_pipeline.bench.train_data import build
from spot_pipeline.policy.fit import fit
from spot_pipeline.policy.train import TrainConfig
from spot_pipeline.sim.evaluate import EvaluateConfig, evaluate, markdown, overall
from spot_pipeline.sim.plots import plot_results
from spot_pipeline.synth.tasks import TASKS

WORKDIR = Path("bench-work/evaluate")


def _model(data, tracker: str, out: Path, steps: int) -> Path:
    """A per-task model, trained once (an existing checkpoint is reused)."""
    if not (out / "policy.safetensors").is_file():
        fit([data.datasets[tracker]], out, TrainConfig(steps=steps))
    return out


def bench_evaluate(
    workdir: Path = WORKDIR,
    episodes: int = 10,
    steps: int = 800,
    extra_episodes: int = 5,
    seed: int = 0,
    tasks: tuple[str, ...] = tuple(TASKS),
) -> dict:
    """Main table: the policy in oracle and perception mode, `episodes` per task (timed: the speed target).
    Extra cells, `extra_episodes` each: the slip, the point-tracking-trained policy, the replay baseline."""
    workdir = Path(workdir)
    out = {"episodes": episodes, "extra_episodes": extra_episodes, "train_steps": steps, "tasks": {}}
    main_cells, extra_cells, main_s = [], [], 0.0
    # The simulator's bodies, grasps and perception use the true meshes, so the policy is trained on
    # tracks of the true meshes too: a policy in a reconstructed mesh's frame would be scored in another.
    for data in build(workdir / "data", tasks=tasks, meshes="exact"):
        rc = _model(data, "render-compare", workdir / "models" / f"{data.task}-rc", steps)
        pt = _model(data, "point-tracking", workdir / "models" / f"{data.task}-pt", steps)
        datasets = [data.datasets["render-compare"]]
        started = time.perf_counter()
        main = evaluate(
            rc,
            workdir / "eval" / data.task / "main",
            EvaluateConfig(episodes=episodes, seed=seed, perturbations=("none",), replay=False),
            datasets=datasets,
        )
        main_s += time.perf_counter() - started
        extra = evaluate(
            rc,
            workdir / "eval" / data.task / "extra",
            EvaluateConfig(
                episodes=extra_episodes, seed=seed, modes=("oracle",), perturbations=("none", "slip")
            ),
            datasets=datasets,
            baseline_model=pt,
        )
        perception_baseline = evaluate(
            pt,
            workdir / "eval" / data.task / "baseline-perception",
            EvaluateConfig(
                episodes=extra_episodes,
                seed=seed,
                modes=("perception",),
                perturbations=("none",),
                replay=False,
            ),
            datasets=datasets,
        )
        for row in perception_baseline["cells"]:
            row["method"] = "point-tracking"
        main_cells += main["cells"]
        extra_cells += [r for r in extra["cells"] if r["method"] != "spot" or r["perturbation"] != "none"]
        extra_cells += perception_baseline["cells"]
        out["tasks"][data.task] = main["tasks"][data.task]
    cells = main_cells + extra_cells
    out.update(
        cells=cells,
        overall=overall(cells),
        main_wall_s=round(main_s, 1),
        main_episodes=len(main_cells) and sum(r["episodes"] for r in main_cells),
    )
    (workdir / "eval").mkdir(parents=True, exist_ok=True)
    (workdir / "eval" / "results.json").write_text(json.dumps(out, indent=2))
    report = {
        "model": "per-task models",
        "config": {"episodes": episodes, "seed": seed},
        "wall_s": out["main_wall_s"],
    }
    (workdir / "eval" / "results.md").write_text(
        markdown({**report, "cells": cells, "overall": out["overall"]})
    )
    plot_results(workdir / "eval" / "success.png", cells)
    return out
