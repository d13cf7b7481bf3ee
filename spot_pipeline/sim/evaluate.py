"""The evaluation: tasks × methods × modes × perturbations, N episodes each, with paired scenes (episode i
of every method starts from the same placement), a Markdown and JSON table, a bar chart and recordings."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spot_pipeline import progress
from spot_pipeline.errors import InputError
from spot_pipeline.policy.policy import Policy
from spot_pipeline.sim import grasp as grasping
from spot_pipeline.sim.assets import TaskAssets, load_assets
from spot_pipeline.sim.checks import CheckConfig, TaskCheck
from spot_pipeline.sim.episode import (
    CONSTRAINT,
    GRASP,
    NONE,
    PERTURBATIONS,
    PLACING,
    TRACKING,
    Episode,
    EpisodeConfig,
    EpisodeResult,
)
from spot_pipeline.sim.perception import MODES, PerceptionConfig
from spot_pipeline.sim.scene import Scene, SceneConfig

SPOT, POINT_TRACKING, REPLAY = "spot", "point-tracking", "replay"
FAILURES = (TRACKING, PLACING, CONSTRAINT, GRASP)


@dataclass
class EvaluateConfig:
    """What to run; the manifest's `evaluate:` section sets these."""

    episodes: int = 10
    seed: int = 0
    modes: tuple[str, ...] = MODES
    perturbations: tuple[str, ...] = (NONE, "slip")
    replay: bool = True  # the open-loop replay baseline (in every mode and perturbation)
    baseline_perturbations: bool = False  # the point-tracking model under perturbations too
    noise_m: float = 0.002
    noise_deg: float = 1.0
    camera_hz: float = 7.5
    max_steps: int = 25
    record: bool = True  # a Rerun recording per episode
    workers: int = 0  # episodes run at once, each in a process of its own (0: one per CPU core)
    weld: bool = False  # debugging only: the source welded to the hand, not held by friction
    check: CheckConfig = field(default_factory=CheckConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)


@dataclass(frozen=True)
class Run:
    """One cell of the table."""

    task: str
    method: str
    mode: str
    perturbation: str


def _runs(config: EvaluateConfig, tasks: list[str], baseline: bool) -> list[Run]:
    for p in config.perturbations:
        if p not in PERTURBATIONS:
            raise InputError(None, f"evaluate: perturbation {p!r} is not one of {', '.join(PERTURBATIONS)}")
    for m in config.modes:
        if m not in MODES:
            raise InputError(None, f"evaluate: mode {m!r} is not one of {', '.join(MODES)}")
    runs = []
    for task in tasks:
        for mode in config.modes:
            for p in config.perturbations:
                runs.append(Run(task, SPOT, mode, p))
                if baseline and (p == NONE or config.baseline_perturbations):
                    runs.append(Run(task, POINT_TRACKING, mode, p))
                if config.replay:
                    runs.append(Run(task, REPLAY, mode, p))
    return runs


def run_episode(
    assets: TaskAssets,
    check: TaskCheck,
    grasps: list,
    policy: Policy | None,
    run: Run,
    index: int,
    config: EvaluateConfig,
    record: Path | None = None,
) -> EpisodeResult:
    """One episode of one cell; the scene depends only on (seed, task, index), so cells are paired."""
    scene_seed = [config.seed, index, sum(map(ord, run.task))]
    scene = Scene(assets, np.random.default_rng(scene_seed), config.scene, grasps=grasps)
    recorder = None
    try:
        episode = Episode(
            scene,
            check,
            policy,
            EpisodeConfig(
                perception=PerceptionConfig(run.mode, config.noise_m, config.noise_deg, config.camera_hz),
                perturbation=run.perturbation,
                max_steps=config.max_steps,
                weld=config.weld,
                seed=config.seed * 1000 + index,
            ),
        )
        if record is not None:
            from spot_pipeline.sim.record import EpisodeRecorder

            recorder = EpisodeRecorder(record, f"eval/{run.task}/{run.method}-{run.mode}-{run.perturbation}")
            recorder.start(episode)
            episode.on_frame = recorder
        replay = assets.nearest_path(scene.X_TS(), scene.riser_m) if policy is None else None
        result = episode.run(grasps, replay)
        if recorder is not None:
            recorder.finish(episode)
        return result
    finally:
        scene.close()


@dataclass
class World:
    """What every episode reads, loaded once per process: the tasks' assets, checks and grasps, and the
    checkpoints of the policies by method (None: the replay baseline)."""

    assets: dict[str, TaskAssets]
    checks: dict[str, TaskCheck]
    grasps: dict[str, list]
    models: dict[str, Path | None]
    policies: dict[str, Policy | None] = field(default_factory=dict)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "policies": {}}  # a worker loads its own from the checkpoints

    def policy(self, method: str) -> Policy | None:
        """The method's policy, loaded at first use."""
        if method not in self.policies:
            model = self.models.get(method)
            self.policies[method] = Policy.load(model) if model is not None else None
        return self.policies[method]

    def episode(self, run: Run, index: int, config: EvaluateConfig, record: Path | None):
        """(run, index, result, wall seconds) of one episode."""
        started = time.perf_counter()
        task = run.task
        policy = self.policy(run.method)
        result = run_episode(
            self.assets[task], self.checks[task], self.grasps[task], policy, run, index, config, record
        )
        return run, index, result, time.perf_counter() - started


_world: World | None = None  # a worker process's


def _start_worker(world: World) -> None:
    global _world
    _world = world


def _worker_episode(run: Run, index: int, config: EvaluateConfig, record: Path | None):
    return _world.episode(run, index, config, record)


def run_episodes(world: World, jobs: list, config: EvaluateConfig) -> Iterator[tuple]:
    """For jobs (run, index, recording path or None), each one's (run, index, result, wall seconds) as
    it finishes: in this process, or in `workers` processes at once (episodes are independent: each
    scene depends only on its seed and index)."""
    workers = config.workers or len(os.sched_getaffinity(0))
    workers = min(workers, len(jobs))
    if workers <= 1:
        for run, i, record in jobs:
            yield world.episode(run, i, config, record)
        return
    # Spawned, not forked: a fork would inherit torch's thread pool and PyBullet's state mid-use.
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=(world,))
    try:
        futures = [pool.submit(_worker_episode, run, i, config, record) for run, i, record in jobs]
        for future in as_completed(futures):
            yield future.result()
    finally:
        pool.shutdown(cancel_futures=True)


def summarise(results: list[EpisodeResult]) -> dict:
    """Success, failure counts and constraint figures of one cell (results in episode order), and each
    episode's own."""
    n = len(results)
    outcomes = [r.outcome for r in results if r.outcome is not None]
    return {
        "episodes": n,
        "success": round(sum(r.success for r in results) / max(n, 1), 3),
        "failures": {f: sum(r.failure == f for r in results) for f in FAILURES},
        "constraint_compliance": round(sum(o.constraint_ok for o in outcomes) / max(len(outcomes), 1), 3),
        "mean_violation_deg": round(
            float(np.mean([o.violation_deg for o in outcomes])) if outcomes else 0.0, 2
        ),
        "mean_position_error_m": round(
            float(np.mean([o.position_error_m for o in outcomes])) if outcomes else 0.0, 4
        ),
        "end_fired": round(sum(r.end_fired for r in results) / max(n, 1), 3),
        "mean_steps": round(float(np.mean([r.steps for r in results])) if results else 0.0, 1),
        "per_episode": [_episode_row(i, r) for i, r in enumerate(results)],
    }


def _episode_row(index: int, result: EpisodeResult) -> dict:
    """One episode's verdict and figures, for finding the scene behind a cell's failures."""
    outcome = result.outcome
    return {
        "episode": index,
        "success": result.success,
        "failure": result.failure,
        "steps": result.steps,
        "end_fired": result.end_fired,
        "position_error_m": round(outcome.position_error_m, 4) if outcome else None,
        "violation_deg": round(outcome.violation_deg, 2) if outcome else None,
        "slipped_deg_m": [round(result.slipped[0], 2), round(result.slipped[1], 4)],
        "pushes": result.pushes,
        "max_tracking_error_m_deg": [
            round(result.max_tracking_error_m, 4),
            round(result.max_tracking_error_deg, 2),
        ],
        "note": result.note,
    }


def evaluate(
    model: Path,
    out: Path,
    config: EvaluateConfig | None = None,
    tasks: list[str] | None = None,
    datasets: list[Path] | None = None,
    baseline_model: Path | None = None,
) -> dict:
    """Evaluate a trained policy in closed loop; writes out/results.json, results.md, success.png and
    out/episodes/**.rrd. The datasets default to those the model was trained on."""
    config = config or EvaluateConfig()
    policy = Policy.load(model)
    baseline = Policy.load(baseline_model) if baseline_model is not None else None
    datasets = [Path(d) for d in (datasets or policy.meta.get("datasets", []))]
    if not datasets:
        raise InputError(Path(model), "the model names no dataset: pass --dataset")
    assets = {a.task: a for folder in datasets for a in load_assets(folder)}
    names = list(tasks or [t for t in policy.tasks if t in assets])
    for name in names:
        if name not in assets:
            raise InputError(
                datasets[0], f"no task {name!r} in the datasets (tasks: {', '.join(sorted(assets))})"
            )
        if name not in policy.tasks:
            raise InputError(Path(model), f"the model was not trained on {name!r}")
    runs = _runs(config, names, baseline is not None)
    checks = {t: TaskCheck(assets[t], config.check) for t in names}
    grasps = {
        t: grasping.candidates(assets[t].source, symmetric_z=assets[t].symmetry.source_z) for t in names
    }
    world = World(
        assets,
        checks,
        grasps,
        {SPOT: model, POINT_TRACKING: baseline_model, REPLAY: None},
        {SPOT: policy, POINT_TRACKING: baseline, REPLAY: None},
    )
    started = time.perf_counter()
    cells: dict[Run, dict[int, EpisodeResult]] = {}
    seconds: dict[Run, float] = {}
    folder = out / "episodes"
    jobs = [
        (run, i, folder / run.task / f"{run.method}-{run.mode}-{run.perturbation}-{i:03d}.rrd")
        if config.record
        else (run, i, None)
        for run in runs
        for i in range(config.episodes)
    ]
    finished = run_episodes(world, jobs, config)
    for run, i, result, wall in progress.track(finished, len(jobs), "episodes", "evaluate"):
        cells.setdefault(run, {})[i] = result
        seconds[run] = seconds.get(run, 0.0) + wall
    cells = {run: [cells[run][i] for i in sorted(cells[run])] for run in runs if run in cells}
    table = []
    for run, results in cells.items():
        table.append({**dataclasses.asdict(run), **summarise(results), "wall_s": round(seconds[run], 1)})
    report = {
        "model": str(model),
        "baseline_model": str(baseline_model) if baseline_model else None,
        "datasets": [str(d) for d in datasets],
        "config": _jsonable(dataclasses.asdict(config)),
        "tasks": {t: {"check": checks[t].kind, "grasp_candidates": len(grasps[t])} for t in names},
        "cells": table,
        "overall": overall(table),
        "wall_s": round(time.perf_counter() - started, 1),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(report, indent=2))
    (out / "results.md").write_text(markdown(report))
    from spot_pipeline.sim.plots import plot_results

    plot_results(out / "success.png", table)
    return report


def overall(table: list[dict]) -> list[dict]:
    """Per (method, mode, perturbation): the mean over tasks and the worst task."""
    groups: dict[tuple, list[dict]] = {}
    for row in table:
        groups.setdefault((row["method"], row["mode"], row["perturbation"]), []).append(row)
    return [
        {
            "method": m,
            "mode": mode,
            "perturbation": p,
            "mean_success": round(float(np.mean([r["success"] for r in rows])), 3),
            "worst_task_success": round(float(np.min([r["success"] for r in rows])), 3),
            "constraint_compliance": round(float(np.mean([r["constraint_compliance"] for r in rows])), 3),
        }
        for (m, mode, p), rows in groups.items()
    ]


def markdown(report: dict) -> str:
    """The report as Markdown tables."""
    lines = [
        "# Closed-loop evaluation",
        "",
        f"Model `{report['model']}`; {report['config']['episodes']} episodes per cell, seed "
        f"{report['config']['seed']}; {report['wall_s']} s.",
        "",
        "| task | method | mode | perturbation | success | tracking | placing | constraint | grasp "
        "| compliance | mean violation (°) | position error (cm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["cells"]:
        f = r["failures"]
        lines.append(
            f"| {r['task']} | {r['method']} | {r['mode']} | {r['perturbation']} | {100 * r['success']:.0f}% "
            f"| {f[TRACKING]} | {f[PLACING]} | {f[CONSTRAINT]} | {f[GRASP]} "
            f"| {100 * r['constraint_compliance']:.0f}% "
            f"| {r['mean_violation_deg']:.1f} | {100 * r['mean_position_error_m']:.1f} |"
        )
    lines += [
        "",
        "| method | mode | perturbation | mean success | worst task | compliance |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["overall"]:
        lines.append(
            f"| {r['method']} | {r['mode']} | {r['perturbation']} | {100 * r['mean_success']:.0f}% "
            f"| {100 * r['worst_task_success']:.0f}% | {100 * r['constraint_compliance']:.0f}% |"
        )
    return "\n".join(lines) + "\n"


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
