"""Train on exported datasets and write the model folder: checkpoint, report, plots, Rerun logs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from spot_pipeline import viz
from spot_pipeline.errors import InputError
from spot_pipeline.policy.data import Demo, dataset_hash, read_dataset, read_symmetries
from spot_pipeline.policy.plots import plot_losses, plot_rollouts
from spot_pipeline.policy.policy import Policy
from spot_pipeline.policy.train import TrainConfig, train

CHECKPOINT_FILE = "policy.safetensors"
ROLLOUT_SEEDS = 3  # rollouts sampled per demo start for the plots and the Rerun view
PLOTTED_DEMOS = 4


def load_demos(datasets: list[Path], tasks: list[str] | None = None) -> tuple[list[Demo], dict]:
    """Every episode of the datasets (only the named tasks, when given) and the tasks' symmetries."""
    demos, symmetries = [], {}
    for folder in datasets:
        demos += read_dataset(folder)
        symmetries.update(read_symmetries(folder))
    if tasks:
        unknown = sorted(set(tasks) - {d.task for d in demos})
        if unknown:
            have = ", ".join(sorted({d.task for d in demos}))
            raise InputError(Path(datasets[0]), f"no task {unknown[0]!r} in the dataset (tasks: {have})")
        demos = [d for d in demos if d.task in tasks]
    if not demos:
        raise InputError(Path(datasets[0]), "the dataset has no episodes to train on")
    return demos, symmetries


def fit(
    datasets: list[Path], out: Path, config: TrainConfig, tasks: list[str] | None = None, rec=None
) -> dict:
    """Train one policy on the datasets' demos; write out/policy.safetensors, model.json, training.png
    and rollouts.png; return the report."""
    demos, symmetries = load_demos(datasets, tasks)
    digest = dataset_hash(list(datasets))
    log_every = max(1, (config.epochs or config.steps) // 200)

    def on_step(step: int, history: dict) -> None:
        if rec is not None and step % log_every == 0:
            rec.stream.set_time("step", sequence=step)
            for key in ("diffusion_loss", "end_loss", "lr"):
                viz.log_scalar(rec, f"training/{key}", history[key][-1])

    meta = {
        "dataset_hash": digest,
        "datasets": [str(d) for d in datasets],
        "train": dataclasses.asdict(config),
    }
    policy, history = train(demos, config, symmetries, on_step=on_step, meta=meta)
    out.mkdir(parents=True, exist_ok=True)
    policy.save(out / CHECKPOINT_FILE)
    plot_losses(out / "training.png", history)
    rollouts = sample_rollouts(policy, demos)
    plot_rollouts(out / "rollouts.png", demos, rollouts)
    if rec is not None:
        _log_rollouts(rec, demos, rollouts)
    tail = max(1, len(history["loss"]) // 20)
    report = {
        "checkpoint": CHECKPOINT_FILE,
        "dataset_hash": digest,
        "tasks": policy.tasks,
        "symmetries": {k: dataclasses.asdict(v) for k, v in symmetries.items() if k in policy.tasks},
        "episodes": len(demos),
        "steps": len(history["loss"]),
        "wall_s": round(history["wall_s"][0], 1),
        "final_diffusion_loss": float(np.mean(history["diffusion_loss"][-tail:])),
        "final_end_loss": float(np.mean(history["end_loss"][-tail:])),
        "config": dataclasses.asdict(config),
        "normaliser": policy.normaliser.to_dict(),
    }
    (out / "model.json").write_text(json.dumps(report, indent=2))
    return report


def sample_rollouts(policy: Policy, demos: list[Demo]) -> list[tuple[str, object]]:
    """A few open-loop rollouts (several seeds) from the first demos' starting poses."""
    out = []
    for demo in demos[:PLOTTED_DEMOS]:
        for seed in range(ROLLOUT_SEEDS):
            out.append(
                (f"{demo.name} seed {seed}", policy.rollout(demo.X_TS[0], demo.task, seed=1000 * seed))
            )
    return out


def _log_rollouts(rec, demos: list[Demo], rollouts: list) -> None:
    for demo in demos:
        viz.log_trajectory(rec, f"demos/{demo.name}", demo.X_TS[:, :3, 3])
    for i, (label, rollout) in enumerate(rollouts):
        viz.log_points(rec, f"rollouts/{i}/keyframes", rollout.X_TS[:, :3, 3], radius=0.004, static=True)
        viz.log_trajectory(rec, f"rollouts/{i}", rollout.X_TS[:, :3, 3])
        viz.log_text(rec, f"rollouts/{i}/label", label)
        for k, p in enumerate(rollout.end_probability):
            rec.stream.set_time("keyframe", sequence=k)
            viz.log_scalar(rec, f"rollouts/{i}/end_probability", float(p))
