"""Track benchmark: every method on synthetic demos of the four tasks and YCB pick-and-place pairs,
scored against the true poses.

The headline setting is what users meet: phone-realism images and meshes reconstructed from the
synthetic scans. The easy case (no realism, the exact meshes) runs beside it for comparison.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
import trimesh

from spot_pipeline import runner
from spot_pipeline.bench.meshes import (
    RECONSTRUCTION_HEADER,
    reconstruction_cells,
    reconstruction_rows,
    true_frames,
)
from spot_pipeline.geometry import rotation_distance
from spot_pipeline.manifest import load_manifest
from spot_pipeline.metrics import add, add_s, auc
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.tasks import TASKS
from spot_pipeline.tracking.model import TrackedObject
from spot_pipeline.tracking.tracks import read_tracks

INSTANCE = {"source": 2, "target": 3}
METHODS = ("render-compare", "icp", "point-tracking")
YCB_PAIRS = ("ycb:025_mug,029_plate", "ycb:010_potted_meat_can,024_bowl")
TASK_SET = (*TASKS, *YCB_PAIRS)
HEADLINE = ("phone", "scan")  # (realism, meshes)
EASY = ("none", "exact")
MIN_VISIBLE = 0.1  # frames where less of the object is seen are not scored (BOP's convention)
RIGHT_M = 0.01  # a track counts as right again once ADD-S stays below this (and 10% of the diameter)


def synth_config(
    task: str, demos: int, seed: int, realism: str = "phone", meshes: str = "scan", **extra
) -> SynthConfig:
    """The benchmark's demos: handheld phone, hand and sensor noise on, natural pace; `meshes` "scan"
    reconstructs the objects from synthetic scans, "exact" gives the true meshes."""
    objects = {"scan": "scan", "exact": "mesh"}[meshes]
    return SynthConfig(
        task, demos=demos, seed=seed, objects=objects, rgb_size=(512, 384), realism=realism, **extra
    )


def bench_track(
    demos_per_task: int = 3,
    seed: int = 0,
    methods=METHODS,
    tasks=TASK_SET,
    settings: tuple[tuple[str, str], ...] = (HEADLINE, EASY),
    workdir: Path | None = None,
) -> dict:
    """Accuracy (ADD and ADD-S AUC, rotation and translation error), losses, registration and speed,
    per (realism, meshes) setting. With a workdir, the demos (and their caches) are kept there and
    reused by the next run with the same demos and seed, so a change to the methods is measured
    without generating the data again."""
    rows, recovery, reconstructions, failures = [], [], [], []
    for realism, meshes in settings:
        setting = {"realism": realism, "meshes": meshes}
        with tempfile.TemporaryDirectory() as tmp:
            root = setting_root(Path(workdir or tmp), realism, meshes, demos_per_task, seed)
            for task in tasks:
                folder = root / folder_name(task)
                generate_once(synth_config(task, demos_per_task, seed, realism, meshes), folder)
                scored = [{**setting, **r} for r in score_folder(folder, task, methods)]
                failures += [r for r in scored if "failed" in r]
                rows += [r for r in scored if "failed" not in r]
                if meshes == "scan":
                    plan = runner.make_plan(folder, until="reconstruct")
                    reconstructions += [
                        {**setting, "task": task, **r} for r in reconstruction_rows(folder, plan)
                    ]
            for case, extra in (
                ("slip", {"slip": (0.45, 15.0, 0.02)}),
                ("look-away", {"look_away": (0.3, 10)}),
            ):
                folder = root / case
                generate_once(synth_config("mug-on-coaster", 1, seed + 1, realism, meshes, **extra), folder)
                for row in score_folder(folder, "mug-on-coaster", methods, keep_errors=True):
                    if "failed" in row:
                        failures.append({**setting, "case": case, **row})
                    elif row["role"] == "source":
                        recovery.append({**setting, "case": case, **_recovery(row, case)})
    return {
        "benchmark": "track",
        "settings": [list(s) for s in settings],
        "summary": summarise(rows),
        "recovery": recovery,
        "reconstructions": reconstructions,
        "failures": failures,
        "rows": rows,
    }


def setting_root(base: Path, realism: str, meshes: str, demos: int, seed: int) -> Path:
    """Where one setting's demos live under a benchmark's work folder (shared by track and export:
    they synthesise the same demos)."""
    return base / f"{realism}-{meshes}-d{demos}-s{seed}"


def folder_name(task: str) -> str:
    """A task's demo folder name (a YCB pair's name has a colon and a comma)."""
    return task.replace(":", "_").replace(",", "_")


def generate_once(config: SynthConfig, folder: Path) -> None:
    """Generate the demos unless a finished folder is already there (spot.yaml is written last)."""
    if not (folder / "spot.yaml").is_file():
        generate(config, folder)


def summarise(rows: list[dict]) -> list[dict]:
    """One line per setting × task × method × role, averaged over demos."""
    out = []
    keys = sorted(
        {(r["realism"], r["meshes"], r["task"], r["method"], r["role"]) for r in rows},
        key=lambda k: (k[0] != HEADLINE[0], k[1] != HEADLINE[1], k[2], METHODS.index(k[3]), k[4]),
    )
    for realism, meshes, task, method, role in keys:
        group = [
            r
            for r in rows
            if (r["realism"], r["meshes"], r["task"], r["method"], r["role"])
            == (realism, meshes, task, method, role)
        ]
        mean = {
            k: round(float(np.mean([r[k] for r in group])), 3)
            for k in group[0]
            if isinstance(group[0][k], float)
        }
        out.append(
            {
                "realism": realism,
                "meshes": meshes,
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
        errors = {
            f"{o.stage}/{o.subject}": str(o.error) for o in runner.run_plan(plan) if o.error is not None
        }
        if errors:  # a failure is a result: reported, and the captures that were tracked still count
            rows.append({"task": task, "method": method, "failed": errors})
        frames = true_frames(folder, plan)
        for node in plan.nodes:
            if node.stage.name == "track" and plan.cache.has("track", node.key):
                entry = plan.cache.entry_dir("track", node.key) / "out"
                rows += _score_capture(folder, node.subject, entry, task, method, keep_errors, frames)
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
    folder: Path,
    capture: str,
    entry: Path,
    task: str,
    method: str,
    keep_errors: bool,
    frames: dict[str, np.ndarray],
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
        X_est, status = tracks[role].X_CO @ frames[name], tracks[role].status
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
    """The summary as a Markdown table: each setting's figures side by side, the headline first."""
    settings = [tuple(s) for s in result.get("settings", [HEADLINE])]
    keyed = {(r["realism"], r["meshes"], r["task"], r["method"], r["role"]): r for r in result["summary"]}
    names = [f"{realism}/{meshes}" for realism, meshes in settings]
    head = " | ".join(f"{n} ADD | {n} ADD-S | {n} fps" for n in names)
    lines = [
        f"| task | method | object | {head} | {names[0]}: rot ° | trans mm | lost | reg ok | reg s |",
        "|---|---|---|" + "---|" * (3 * len(settings) + 5),
    ]
    rows = sorted({k[2:] for k in keyed}, key=lambda k: (k[0], METHODS.index(k[1]), k[2]))
    for task, method, role in rows:
        cells = []
        for s in settings:
            r = keyed.get((*s, task, method, role))
            cells += (
                ["–"] * 3
                if r is None
                else [f"{r['add_auc']:.1f}", f"{r['adds_auc']:.1f}", f"{r['tracking_fps']:.0f}"]
            )
        name = next(
            keyed[(*s, task, method, role)]["object"] for s in settings if (*s, task, method, role) in keyed
        )
        first = keyed.get((*settings[0], task, method, role))
        detail = (
            ["–"] * 5
            if first is None
            else [
                f"{first['rotation_error_deg']:.2f}",
                f"{first['translation_error_mm']:.1f}",
                f"{100 * first['lost_rate']:.1f}%",
                f"{100 * first['registration_success']:.0f}%",
                f"{first['registration_s']:.2f}",
            ]
        )
        lines.append(f"| {task} | {method} | {name} | {' | '.join(cells)} | {' | '.join(detail)} |")
    for f in result.get("failures", []):
        lines.append(
            f"\nfailed: {f['realism']}/{f['meshes']} {f.get('case', f['task'])} {f['method']}: {f['failed']}"
        )
    if result.get("reconstructions"):
        lines += [
            "",
            "Reconstructed meshes against the true ones; completeness over the true surface the scan saw,"
            " and (whole) over all of it:",
            "",
            RECONSTRUCTION_HEADER,
            "|" + "---|" * (RECONSTRUCTION_HEADER.count("|") - 1),
        ]
        lines += [f"| {r['task']} | {reconstruction_cells(r)} |" for r in result["reconstructions"]]
    return "\n".join(lines)
