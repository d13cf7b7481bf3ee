"""Training benchmark: per-task policies (8 demos each) and one language-conditioned multi-task policy,
trained on the pipeline's own exports, rolled out open loop from 4 held-out demos' starting poses and
scored against the truth; the same for policies trained on point-tracking tracks; speed of training
and of one prediction."""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline import runner
from spot_pipeline.bench.meshes import true_frames
from spot_pipeline.bench.predict import predict_times_ms
from spot_pipeline.bench.track import HEADLINE, setting_root
from spot_pipeline.bench.train_data import BenchData, build
from spot_pipeline.geometry import invert, rotation_distance
from spot_pipeline.policy.data import Demo, Symmetry, read_dataset, read_symmetries
from spot_pipeline.policy.policy import Policy
from spot_pipeline.policy.train import TrainConfig, train
from spot_pipeline.synth.meshes import OBJECTS
from spot_pipeline.synth.tasks import TASKS
from spot_pipeline.trajectory.canonical import tilt

SUCCESS_M, SUCCESS_DEG = 0.02, 10.0
UPRIGHT_DEG = 10.0  # the tilt allowed outside a pour
_TURNS = np.linspace(0, 2 * np.pi, 360, endpoint=False)


def _rz(angles: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.outer(angles, [0.0, 0.0, 1.0])).as_matrix()  # (N, 3, 3)


def pose_error(X_a: np.ndarray, X_b: np.ndarray, symmetry: Symmetry) -> tuple[float, float]:
    """Translation (m) and rotation (deg) error between two X_TS, up to the objects' symmetries: a
    symmetric target makes every turn about its axis equivalent, a symmetric source every turn about
    its own."""
    if symmetry.target_z:
        r_a, r_b = np.hypot(*X_a[:2, 3]), np.hypot(*X_b[:2, 3])
        dt = float(np.hypot(r_a - r_b, X_a[2, 3] - X_b[2, 3]))
    else:
        dt = float(np.linalg.norm(X_a[:3, 3] - X_b[:3, 3]))
    R_a = X_a[:3, :3][None]
    if symmetry.target_z:
        R_a = _rz(_TURNS) @ R_a
    if symmetry.source_z:
        R_a = R_a @ _rz(_TURNS)
    return dt, float(np.degrees(rotation_distance(R_a, X_b[None, :3, :3]).min()))


def tilt_ok(task: str, X_TS: np.ndarray) -> bool:
    """The task's tilt rule along a trajectory: the plate flat throughout; the kettle upright except
    with its spout over the mug."""
    lean = np.degrees(tilt(X_TS))
    if task == "plate-into-oven":
        return bool((lean < UPRIGHT_DEG).all())
    if task == "pour-water":
        spec = TASKS[task]
        c = spec.constraints(OBJECTS[spec.source](), OBJECTS[spec.target]())
        tip = X_TS[:, :3, :3] @ np.array(c["spout_tip"]) + X_TS[:, :3, 3]  # (N, 3) in the mug's frame
        over_mug = np.hypot(tip[:, 0], tip[:, 1]) <= c["target_radius_m"] + 0.01
        return bool(((lean < UPRIGHT_DEG) | over_mug).all())
    return True


def held_out_truth(data: BenchData, captures: list[str]) -> list[dict]:
    """The held-out demos' true start and final X_TS (the demo's first and last moving frames), in the
    frames of the meshes the pipeline used (a reconstructed mesh has its own), as the policy sees them."""
    frames = true_frames(data.folder, runner.make_plan(data.folder, until="reconstruct"))
    out = []
    for capture in captures:
        info = json.loads((data.folder / "gt" / capture / "info.json").read_text())
        X_MO_source, X_MO_target = (frames[info["objects"][role]] for role in ("source", "target"))
        X_TS = X_MO_target @ np.load(data.folder / "gt" / capture / "poses.npz")["X_TS"] @ invert(X_MO_source)
        start = min(v[0] for v in info["segments"].values())
        end = max(v[1] for v in info["segments"].values())
        out.append({"capture": capture, "start": X_TS[start], "final": X_TS[end]})
    return out


def end_state_error(policy: Policy, demo: Demo) -> int | None:
    """Keyframes between where the classifier first fires along a demo's own keyframes after the first
    (a policy judges the end once it has acted) and its last keyframe (None: it never fires)."""
    keys = demo.keyframes
    for i, k in enumerate(keys[1:], start=1):
        history = demo.X_TS[[0, keys[i - 1], k]]  # the start, the keyframe before, this one
        if policy.end_probability(history, demo.task) > policy.config.end_threshold:
            return i - (len(keys) - 1)
    return None


def score(
    policy: Policy, task: str, truths: list[dict], demos: list[Demo], symmetry: Symmetry, seeds: int
) -> dict:
    """Rollouts from each held-out start (several seeds): success, tilt rule, end-state timing."""
    rows = []
    for truth in truths:
        for seed in range(seeds):
            rollout = policy.rollout(truth["start"], task, seed=1000 * seed)
            dt, dr = pose_error(rollout.X_TS[-1], truth["final"], symmetry)
            rows.append(
                {
                    "capture": truth["capture"],
                    "seed": seed,
                    "final_error_m": dt,
                    "final_error_deg": dr,
                    "success": dt <= SUCCESS_M and dr <= SUCCESS_DEG,
                    "tilt_ok": tilt_ok(task, rollout.X_TS),
                    "fired": rollout.done,
                    "steps": len(rollout.X_TS) - 1,
                }
            )
    end_errors = [end_state_error(policy, d) for d in demos]
    return {
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "tilt_ok_rate": float(np.mean([r["tilt_ok"] for r in rows])),
        "fired_rate": float(np.mean([r["fired"] for r in rows])),
        "final_error_m_median": float(np.median([r["final_error_m"] for r in rows])),
        "final_error_deg_median": float(np.median([r["final_error_deg"] for r in rows])),
        "end_within_1_keyframe": float(np.mean([e is not None and abs(e) <= 1 for e in end_errors])),
        "end_errors_keyframes": end_errors,
        "rollouts": rows,
    }


def predict_latency_ms(policy: Policy, demo: Demo, repeats: int = 50) -> float:
    """Median wall time of one predict (batch 1, all DDIM steps)."""
    return float(np.median(predict_times_ms(policy, demo.X_TS[[0, 0]], demo.task, repeats)))


def bench_train(
    workdir: Path | None = None,
    demos: int = 12,
    train_demos: int = 8,
    seed: int = 0,
    config: TrainConfig | None = None,
    multi_task_steps: int | None = None,
    rollout_seeds: int = 5,
    tasks=tuple(TASKS),
    settings: tuple[tuple[str, str], ...] = (HEADLINE,),
) -> dict:
    """Per-task and multi-task policies on render-and-compare tracks, per-task on point-tracking ones,
    for each setting (realism, meshes) of the synthetic demos."""
    config = config or TrainConfig()
    result = {
        "benchmark": "train",
        "config": {
            "demos": demos,
            "train_demos": train_demos,
            "seed": seed,
            "rollout_seeds": rollout_seeds,
            "train": dataclasses.asdict(config),
            "multi_task_steps": multi_task_steps or config.steps * len(tasks),
        },
        "settings": [list(s) for s in settings],
        "episodes": {},
        "train_wall_s": {},
        "predict_ms": {},
        "summary": [],
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for realism, meshes in settings:
            name = f"{realism}/{meshes}"
            root = setting_root(Path(workdir or tmp), realism, meshes, demos, seed)
            data = build(root, demos, seed, tasks=tasks, realism=realism, meshes=meshes)
            one = _train_and_score(data, train_demos, config, multi_task_steps, rollout_seeds)
            rows = [{"realism": realism, "meshes": meshes, **r} for r in one["rows"]]
            result["episodes"].update({f"{name}/{k}": v for k, v in one["episodes"].items()})
            result["train_wall_s"].update({f"{name}/{k}": v for k, v in one["timing"].items()})
            result["predict_ms"][name] = round(one["latency"], 2)
            result["summary"] += [{k: v for k, v in r.items() if k != "rollouts"} for r in rows]
            result["rows"] += rows
    return result


def _train_and_score(
    data: list[BenchData],
    train_demos: int,
    config: TrainConfig,
    multi_task_steps: int | None,
    rollout_seeds: int,
) -> dict:
    """Train every policy on one setting's datasets and score it on the held-out demos."""
    split, held_captures = {}, {}
    for d in data:
        captures = sorted(p.name for p in (d.folder / "demos").iterdir())
        held_captures[d.task] = captures[train_demos:]
        for tracker, folder in d.datasets.items():
            # Split by capture: a tracker whose export skipped a demo trains on fewer, never on a
            # held-out one.
            episodes = read_dataset(folder)
            train_set = [e for e in episodes if e.capture in captures[:train_demos]]
            held = [e for e in episodes if e.capture in held_captures[d.task]]
            split[d.task, tracker] = (train_set, held, read_symmetries(folder))
    rows, timing, trained = [], {}, {}
    for d in data:
        for tracker in d.datasets:
            train_set, _, symmetries = split[d.task, tracker]
            policy, history = train(train_set, config, symmetries)
            trained[d.task, tracker] = policy
            timing[f"{d.task}/{tracker}"] = round(history["wall_s"][0], 1)
    multi = None
    if len(data) > 1:
        all_train = [e for d in data for e in split[d.task, "render-compare"][0]]
        symmetries = {k: v for d in data for k, v in split[d.task, "render-compare"][2].items()}
        steps = multi_task_steps or config.steps * len(data)
        multi, history = train(all_train, dataclasses.replace(config, steps=steps), symmetries)
        timing["multi-task/render-compare"] = round(history["wall_s"][0], 1)
    for d in data:
        _, held_out, symmetries = split[d.task, "render-compare"]
        truths = held_out_truth(d, held_captures[d.task])
        symmetry = symmetries.get(d.task, Symmetry())
        models = [(f"per-task/{t}", trained[d.task, t], split[d.task, t][1]) for t in d.datasets]
        if multi is not None:
            models.append(("multi-task/render-compare", multi, held_out))
        for name, policy, demos_held in models:
            result = score(policy, d.task, truths, demos_held, symmetry, rollout_seeds)
            rows.append({"task": d.task, "model": name, **result})
    first = data[0]
    first_demo = split[first.task, "render-compare"][0][0]
    latency = predict_latency_ms(trained[first.task, "render-compare"], first_demo)
    return {
        "rows": rows,
        "timing": timing,
        "latency": latency,
        "episodes": {f"{t}/{k}": [len(v[0]), len(v[1])] for (t, k), v in split.items()},
    }


def table(result: dict) -> str:
    """One line per setting × task × model, and the timings, as Markdown."""
    lines = [
        "| setting | task | model | success (2 cm, 10°) | tilt kept | end fired | end ±1 keyframe | "
        "median error |",
        "|---|---|---|---|---|---|---|---|",
    ]
    by_model = defaultdict(list)
    for r in result["summary"]:
        setting = f"{r.get('realism', '?')}/{r.get('meshes', '?')}"
        by_model[setting, r["model"]].append(r["success_rate"])
        lines.append(
            f"| {setting} | {r['task']} | {r['model']} | {100 * r['success_rate']:.0f}% | "
            f"{100 * r['tilt_ok_rate']:.0f}% | "
            f"{100 * r['fired_rate']:.0f}% | {100 * r['end_within_1_keyframe']:.0f}% | "
            f"{100 * r['final_error_m_median']:.1f} cm, {r['final_error_deg_median']:.1f}° |"
        )
    means = ", ".join(f"{s} {m} {100 * np.mean(v):.0f}%" for (s, m), v in by_model.items())
    times = ", ".join(f"{k} {v} s" for k, v in result["train_wall_s"].items())
    predict = result["predict_ms"]
    predict = ", ".join(f"{k} {v}" for k, v in predict.items()) if isinstance(predict, dict) else predict
    lines += [f"\nmean success: {means}", f"training: {times}", f"one predict (ms): {predict}"]
    return "\n".join(lines)
