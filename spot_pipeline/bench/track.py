"""Track benchmark: every method on synthetic demos of the four tasks, scored against the true poses."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
import trimesh

from spot_pipeline import runner
from spot_pipeline.geometry import rotation_distance
from spot_pipeline.manifest import load_manifest
from spot_pipeline.metrics import add, add_s, auc
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.tasks import TASKS
from spot_pipeline.tracking.model import TrackedObject
from spot_pipeline.tracking.tracks import read_tracks

INSTANCE = {"source": 2, "target": 3}
METHODS = ("render-compare", "icp", "point-tracking")
MIN_VISIBLE = 0.1  # frames where less of the object is seen are not scored (BOP's convention)
RIGHT_M = 0.01  # a track counts as right again once ADD-S stays below this (and 10% of the diameter)


def synth_config(task: str, demos: int, seed: int, **extra) -> SynthConfig:
    """The benchmark's demos: handheld phone, hand and sensor noise on, meshes given, natural pace."""
    return SynthConfig(task, demos=demos, seed=seed, objects="mesh", rgb_size=(512, 384), **extra)


def bench_track(demos_per_task: int = 3, seed: int = 0, methods=METHODS, tasks=tuple(TASKS)) -> dict:
    """Accuracy (ADD and ADD-S AUC, rotation and translation error), losses, registration and speed."""
    rows, recovery = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for task in tasks:
            folder = Path(tmp) / task
            generate(synth_config(task, demos_per_task, seed), folder)
            rows += score_folder(folder, task, methods)
        for case, extra in (("slip", {"slip": (0.45, 15.0, 0.02)}), ("look-away", {"look_away": (0.3, 10)})):
            folder = Path(tmp) / case
            generate(synth_config("mug-on-coaster", 1, seed + 1, **extra), folder)
            for row in score_folder(folder, "mug-on-coaster", methods, keep_errors=True):
                if row["role"] == "source":
                    recovery.append({"case": case, **_recovery(row, case)})
    return {"benchmark": "track", "summary": summarise(rows), "recovery": recovery, "rows": rows}


def summarise(rows: list[dict]) -> list[dict]:
    """One line per task × method × role, averaged over demos."""
    out = []
    keys = sorted(
        {(r["task"], r["method"], r["role"]) for r in rows}, key=lambda k: (k[0], METHODS.index(k[1]), k[2])
    )
    for task, method, role in keys:
        group = [r for r in rows if (r["task"], r["method"], r["role"]) == (task, method, role)]
        mean = {
            k: round(float(np.mean([r[k] for r in group])), 3)
            for k in group[0]
            if isinstance(group[0][k], float)
        }
        out.append(
            {
                "task": task,
                "method": method,
                "role": role,
                "object": group[0]["object"],
                "demos": len(group),
                **mean,
            }
        )
    return out


def score_folder(folder: Path, task: str, methods=METHODS, keep_errors: bool = False) -> list[dict]:
    """Run ingest → segment → track with each method over a synthetic folder; score every track."""
    rows = []
    for method in methods:
        plan = runner.make_plan(folder, overrides={"track": {"method": method}}, until="track")
        errors = {o.subject: str(o.error) for o in runner.run_plan(plan) if o.error is not None}
        if errors:
            raise RuntimeError(f"track benchmark: {errors}")
        for node in plan.nodes:
            if node.stage.name == "track":
                entry = plan.cache.entry_dir("track", node.key) / "out"
                rows += _score_capture(folder, node.subject, entry, task, method, keep_errors)
    return rows


def visibility(
    folder: Path, capture: str, obj: TrackedObject, role: str, X_CO: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Share of the object's pixels that the true masks show, per frame (N,)."""
    out = []
    for i, (pose, k) in enumerate(zip(X_CO, K, strict=True)):
        labels = cv2.imread(str(folder / "gt" / capture / "masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        full = (obj.render_in_image(k, pose, (labels.shape[1], labels.shape[0])) > 0).sum()
        out.append((labels == INSTANCE[role]).sum() / full if full else 0.0)
    return np.array(out)


def _score_capture(
    folder: Path, capture: str, entry: Path, task: str, method: str, keep_errors: bool
) -> list[dict]:
    info = json.loads((folder / "gt" / capture / "info.json").read_text())
    truth = np.load(folder / "gt" / capture / "poses.npz")
    tracks = read_tracks(entry / "tracks.parquet")
    report = json.loads((entry / "track.json").read_text())
    K = np.array(info["K_depth"])
    symmetric = {role: spec.symmetry is not None for role, spec in load_manifest(folder).objects.items()}
    rows = []
    for role, name in info["objects"].items():
        obj = TrackedObject(name, trimesh.load(folder / "gt" / "meshes" / f"{name}.ply", force="mesh"))
        X_est, status = tracks[role].X_CO, tracks[role].status
        X_true = truth[f"X_CO_{role}"]
        seen = visibility(folder, capture, obj, role, X_true, np.repeat(K[None], len(X_true), 0))
        scored = seen >= MIN_VISIBLE
        e_add, e_adds = add(X_est, X_true, obj.samples_O), add_s(X_est, X_true, obj.samples_O)
        rot = np.degrees(rotation_distance(X_est[:, :3, :3], X_true[:, :3, :3]))
        trans = np.linalg.norm(X_est[:, :3, 3] - X_true[:, :3, 3], axis=1)
        meta = report["objects"][role]
        diameter = obj.diameter
        row = {
            "task": task,
            "method": method,
            "capture": capture,
            "role": role,
            "object": name,
            "frames": len(X_est),
            "scored_frames": int(scored.sum()),
            "add_auc": auc(e_add[scored]),
            "adds_auc": auc(e_adds[scored]),
            # YCB-Video's ADD(-S): ADD-S for the objects the manifest declares symmetric, ADD for the rest.
            "add_or_adds_auc": auc((e_adds if symmetric[role] else e_add)[scored]),
            "rotation_error_deg": float(rot[scored].mean()),
            "translation_error_mm": float(trans[scored].mean() * 1000),
            "lost_rate": float((status == "lost").mean()),
            "registration_success": float(e_adds[0] < 0.1 * diameter),
            "registration_s": float(meta["registration_s"]),
            "tracking_fps": float(meta["tracking_fps"]),
        }
        if keep_errors:
            row.update(
                adds=e_adds.tolist(),
                visible=seen.tolist(),
                diameter=diameter,
                status=status.tolist(),
                slip_frame=info.get("slip_frame"),
            )
        rows.append(row)
    return rows


def _recovery(row: dict, case: str) -> dict:
    """Frames from the object being visible again after the event to the track staying right for 10 frames."""
    adds, seen = np.array(row.pop("adds")), np.array(row.pop("visible"))
    good = adds < min(0.1 * row.pop("diameter"), RIGHT_M)
    row.pop("status")
    if case == "slip":
        event = int(row.pop("slip_frame"))
    else:
        row.pop("slip_frame")
        hidden = np.nonzero(seen < MIN_VISIBLE)[0]
        event = int(hidden[-1]) + 1 if len(hidden) else 0
    settled = next((i for i in range(event, len(seen)) if seen[i] >= 0.5), len(seen))
    right = next((i for i in range(settled, len(good)) if good[i : i + 10].all()), None)
    return {
        "method": row["method"],
        "event_frame": event,
        "visible_frame": settled,
        "recovered_frame": right,
        "frames_to_recover": None if right is None else right - settled,
        "hidden_frames": int((seen < MIN_VISIBLE).sum()),
    }


def table(result: dict) -> str:
    """The summary as a Markdown table."""
    lines = [
        "| task | method | object | ADD AUC | ADD-S AUC | ADD(-S) AUC | rot ° | trans mm | lost | reg ok "
        "| reg s | fps |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["summary"]:
        lines.append(
            f"| {r['task']} | {r['method']} | {r['object']} | {r['add_auc']:.1f} | {r['adds_auc']:.1f} | "
            f"{r['add_or_adds_auc']:.1f} | "
            f"{r['rotation_error_deg']:.2f} | {r['translation_error_mm']:.1f} | "
            f"{100 * r['lost_rate']:.1f}% | "
            f"{100 * r['registration_success']:.0f}% | {r['registration_s']:.2f} | {r['tracking_fps']:.0f} |"
        )
    return "\n".join(lines)
