"""Export benchmark: synthetic demos of the four tasks through the whole pipeline, the exported
source-in-target trajectories scored against the truth; and one cold run of 8 demos, timed per stage."""

from __future__ import annotations

import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline import runner
from spot_pipeline.bench.meshes import true_frames
from spot_pipeline.bench.track import (
    EASY,
    HEADLINE,
    MIN_VISIBLE,
    folder_name,
    generate_once,
    setting_root,
    synth_config,
    visibility,
)
from spot_pipeline.geometry import invert
from spot_pipeline.metrics import add_s, auc
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.meshes import OBJECTS
from spot_pipeline.synth.tasks import TASKS
from spot_pipeline.tracking.model import TrackedObject
from spot_pipeline.tracking.tracks import poses_from_columns
from spot_pipeline.trajectory.canonical import average_pose, tilt

POUR_ZONE = ("tilt", "pour", "untilt")  # pour-water segments where the kettle may lean


def bench_export(
    demos_per_task: int = 3,
    seed: int = 0,
    timed_demos: int = 8,
    tasks=tuple(TASKS),
    settings: tuple[tuple[str, str], ...] = (HEADLINE, EASY),
    workdir: Path | None = None,
) -> dict:
    """Accuracy of the exported trajectories per setting (realism, meshes) and task, and the wall time
    of a cold `run`. With a workdir, the demos are kept there and reused (the same as bench track's)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for realism, meshes in settings:
            root = setting_root(Path(workdir or tmp), realism, meshes, demos_per_task, seed)
            for task in tasks:
                folder = root / folder_name(task)
                generate_once(synth_config(task, demos_per_task, seed, realism, meshes), folder)
                plan = runner.make_plan(folder, overrides={"export": {"format": "lerobot"}})
                _run(plan)
                frames = true_frames(folder, plan)
                rows += [
                    {"realism": realism, "meshes": meshes, **score_episode(folder, plan, c, task, frames)}
                    for c in _captures(plan)
                ]
        timing = time_cold_run(Path(tmp) / "timed", timed_demos, seed) if timed_demos else None
    return {
        "benchmark": "export",
        "settings": [list(s) for s in settings],
        "summary": summarise(rows),
        "timing": timing,
        "rows": rows,
    }


def _run(plan) -> list:
    outcomes = runner.run_plan(plan)
    errors = {f"{o.stage}/{o.subject}": str(o.error) for o in outcomes if o.error is not None}
    if errors:
        raise RuntimeError(f"export benchmark: {errors}")
    return outcomes


def _captures(plan) -> list[str]:
    return sorted(n.subject for n in plan.nodes if n.stage.name == "keyframe")


def score_episode(folder: Path, plan, capture: str, task: str, frames: dict[str, np.ndarray]) -> dict:
    """One episode against the truth: ADD-S of X_TS, grasp/release frames, tilt and keyframes.

    `frames`: per object, the true frame in the frame of the mesh the pipeline used (`true_frames`).
    """
    entry = plan.cache.entry_dir("keyframe", plan.node("keyframe", capture).key) / "out"
    columns = {k: np.asarray(v) for k, v in pq.read_table(entry / "trajectory.parquet").to_pydict().items()}
    report = json.loads((entry / "keyframes.json").read_text())
    info = json.loads((folder / "gt" / capture / "info.json").read_text())
    truth = np.load(folder / "gt" / capture / "poses.npz")
    X_TS, X_WT = poses_from_columns(columns), poses_from_columns(columns, "target_w")
    X_MO_source, X_MO_target = frames[info["objects"]["source"]], frames[info["objects"]["target"]]
    X_TS = invert(X_MO_target) @ X_TS @ X_MO_source  # in the true objects' frames
    X_WT = X_WT @ X_MO_target
    X_TS_raw_truth = truth["X_TS"]
    name = info["objects"]["source"]
    source = TrackedObject(name, trimesh.load(folder / "gt" / "meshes" / f"{name}.ply", force="mesh"))
    target_name = info["objects"]["target"]
    target = TrackedObject(target_name, trimesh.load(folder / "gt" / "meshes" / f"{target_name}.ply"))
    # A target that looks the same turned about its axis (a coaster; a mug whose handle is hidden) has
    # no yaw to find: where the turn it was found at is equivalent (ADD-S under 5 mm, or a solid of
    # revolution), the truth is expressed in that turn, as ADD-S forgives the target itself.
    offset = average_pose(invert(truth["X_WO_target"]) @ X_WT)
    yaw = np.eye(4)
    yaw[:3, :3] = Rotation.from_rotvec([0, 0, np.arctan2(offset[1, 0], offset[0, 0])]).as_matrix()
    equivalent = (
        OBJECTS[target_name]().symmetric_about_z
        or add_s(yaw[None], np.eye(4)[None], target.samples_O)[0] < 0.005
    )
    X_TS_true = invert(yaw) @ X_TS_raw_truth if equivalent else X_TS_raw_truth
    K = np.array(info["K_depth"])
    seen = visibility(
        folder, capture, source, "source", truth["X_CO_source"], np.repeat(K[None], len(X_TS), 0)
    )
    inside = columns["stage"] >= 0
    errors = add_s(X_TS, X_TS_true, source.samples_O)
    starts = min(v[0] for v in info["segments"].values())
    stops = max(v[1] for v in info["segments"].values())
    segments = report["segments"]
    tilt_error = np.degrees(np.abs(tilt(X_TS) - tilt(X_TS_true)))
    constrained = inside.copy()
    if task == "pour-water":
        for label in POUR_ZONE:
            a, b = info["segments"][label]
            constrained[a : b + 1] = False
    return {
        "task": task,
        "capture": capture,
        "frames": len(X_TS),
        "exported_frames": int(inside.sum()),
        "adds_auc": auc(errors[inside & (seen >= MIN_VISIBLE)]),
        "adds_auc_all_frames": auc(errors[inside]),
        "adds_auc_unaligned": auc(
            add_s(X_TS, X_TS_raw_truth, source.samples_O)[inside & (seen >= MIN_VISIBLE)]
        ),
        "target_turn_deg": float(np.degrees(np.arctan2(offset[1, 0], offset[0, 0]))),
        "target_turn_equivalent": bool(equivalent),
        "hidden_share": float((seen[inside] < MIN_VISIBLE).mean()),
        "grasp_error_frames": float(segments[0]["grasp"] - starts) if segments else float("nan"),
        "release_error_frames": float(segments[-1]["release"] - stops) if segments else float("nan"),
        "grasp_vs_hand_frames": float(segments[0]["grasp"] - info["grasp_frame"])
        if segments
        else float("nan"),
        "stages": len(segments),
        "keyframes": float(columns["is_keyframe"].sum()),
        "tilt_error_max_deg": float(tilt_error[constrained].max()) if constrained.any() else 0.0,
        "tilt_checked": task in ("pour-water", "plate-into-oven"),
    }


def summarise(rows: list[dict]) -> list[dict]:
    """Per setting and task: mean ADD-S AUC, the largest grasp/release/tilt errors, keyframes per
    episode."""
    out = []
    by_task = defaultdict(list)
    for r in rows:
        by_task[r["realism"], r["meshes"], r["task"]].append(r)
    for (realism, meshes, task), group in by_task.items():
        out.append(
            {
                "realism": realism,
                "meshes": meshes,
                "task": task,
                "episodes": len(group),
                "adds_auc": round(float(np.mean([r["adds_auc"] for r in group])), 2),
                "adds_auc_all_frames": round(float(np.mean([r["adds_auc_all_frames"] for r in group])), 2),
                "grasp_error_max_frames": float(max(abs(r["grasp_error_frames"]) for r in group)),
                "release_error_max_frames": float(max(abs(r["release_error_frames"]) for r in group)),
                "tilt_error_max_deg": round(float(max(r["tilt_error_max_deg"] for r in group)), 2),
                "keyframes_mean": round(float(np.mean([r["keyframes"] for r in group])), 1),
            }
        )
    return out


def time_cold_run(folder: Path, demos: int, seed: int) -> dict:
    """`run` over a fresh folder of demos of one task (objects from scans), cold cache: wall time and
    the share of each stage."""
    generate(SynthConfig("mug-on-coaster", demos=demos, seed=seed), folder)
    plan = runner.make_plan(folder)
    started = time.perf_counter()
    outcomes = _run(plan)
    total = time.perf_counter() - started
    per_stage = defaultdict(float)
    for o in outcomes:
        per_stage[o.stage] += o.wall_s or 0.0
    return {
        "task": "mug-on-coaster",
        "demos": demos,
        "wall_s": round(total, 1),
        "stage_s": {k: round(v, 1) for k, v in per_stage.items()},
        "stage_share": {k: round(v / total, 3) for k, v in per_stage.items()},
    }


def table(result: dict) -> str:
    """The summary, each setting side by side per task, and the timing as Markdown."""
    settings = [tuple(s) for s in result["settings"]]
    names = " · ".join(f"{r}/{m}" for r, m in settings)
    lines = [
        f"ADD-S AUC of X_TS (on the frames where the source is seen, and on all); the largest grasp,\n"
        f"release (frames) and tilt (degrees) errors. Each cell: {names}.\n",
        "| task | episodes | ADD-S AUC (seen) | ADD-S AUC (all) | grasp Δ | release Δ | tilt Δ ° |",
        "|---|---|---|---|---|---|---|",
    ]
    by_key = {(r["realism"], r["meshes"], r["task"]): r for r in result["summary"]}
    for task in dict.fromkeys(r["task"] for r in result["summary"]):
        cells = [by_key.get((*s, task)) for s in settings]

        def cell(key: str, fmt: str, cells=cells) -> str:
            return " · ".join("–" if c is None else format(c[key], fmt) for c in cells)

        lines.append(
            f"| {task} | {cell('episodes', 'd')} | {cell('adds_auc', '.1f')} | "
            f"{cell('adds_auc_all_frames', '.1f')} | {cell('grasp_error_max_frames', '.0f')} | "
            f"{cell('release_error_max_frames', '.0f')} | {cell('tilt_error_max_deg', '.2f')} |"
        )
    t = result["timing"]
    if t is None:
        return "\n".join(lines)
    shares = ", ".join(f"{k} {100 * v:.0f}%" for k, v in t["stage_share"].items())
    lines.append(f"\ncold `run` of {t['demos']} {t['task']} demos: {t['wall_s']} s ({shares})")
    return "\n".join(lines)
