"""Track: the 6-D pose of the source and the target in every frame, with a confidence and a status."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import trimesh

from spot_pipeline import progress, viz
from spot_pipeline.camera import backproject
from spot_pipeline.capture import Capture
from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, pose_from_quat, pose_to_quat
from spot_pipeline.segment.detect import redetect
from spot_pipeline.segment.match import ObjectTemplate
from spot_pipeline.tracking.baselines import IcpTracker, PointTracker
from spot_pipeline.tracking.config import TrackConfig, for_role
from spot_pipeline.tracking.model import Observation, TrackedObject, nearest_depth
from spot_pipeline.tracking.register import RegisterConfig, register
from spot_pipeline.tracking.tracker import LOST, REINIT, ObjectTracker
from spot_pipeline.tracking.tracks import POSE_COLUMNS

NAME = "track"
VERSION = "1"
SCOPE = "capture"
KINDS = ("demo",)
UPSTREAM = ("ingest", "reconstruct", "segment")
LIBRARIES = (
    "spot_pipeline.tracking",
    "spot_pipeline.render",
    "spot_pipeline.segment",
    "spot_pipeline.camera",
)
PUBLISH = {"tracks.parquet": "{subject}/tracks.parquet", "track.json": "{subject}/track.json"}
METHODS = ("render-compare", "icp", "point-tracking")


@dataclass
class Params:
    """Parameters of the track stage."""

    method: str = "render-compare"  # render-compare | icp | point-tracking
    lose: float = 0.5  # render-and-compare confidence below which an object is lost
    recover: float = 0.7  # confidence needed to take a lost object back
    viewpoints: int = 1  # icosphere subdivisions of the registration (1: 42 views, 2: 162)
    in_plane: int = 12
    log_every: int = 2  # every n-th frame's overlay goes to Rerun


def context(manifest, subject: str) -> dict:
    """Each role's object name, and which are declared symmetric about z."""
    return {
        "objects": {role: o.name for role, o in manifest.objects.items()},
        "symmetric_z": {role: o.symmetry == "z" for role, o in manifest.objects.items()},
    }


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Register each object in frame 0 from its segment mask, then track it through the capture."""
    if params.method not in METHODS:
        raise InputError(inputs.subject, f"track.method {params.method!r} is not one of {', '.join(METHODS)}")
    capture = Capture(inputs["ingest"].path)
    segment = inputs["segment"].path
    detections = json.loads((segment / "detections.json").read_text())
    objects = {
        role: TrackedObject(
            name,
            trimesh.load(inputs["reconstruct"][name].path / "mesh.ply", force="mesh"),
            symmetric_z=inputs.context["symmetric_z"][role],
        )
        for role, name in inputs.context["objects"].items()
    }
    first = capture.frame(0)
    register_config = RegisterConfig(
        subdivisions=params.viewpoints, in_plane=params.in_plane, cells=32, refine_best=8
    )
    trackers, report = {}, {"method": params.method, "objects": {}}
    for role, obj in objects.items():
        mask = cv2.imread(str(segment / "masks" / f"{obj.name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        _check_units(obj, first, mask, segment / "masks" / f"{obj.name}.png")
        extra = detections.get(role, {}).get("X_CO")
        started = time.perf_counter()
        found = register(
            Observation(first.depth, first.K, first.rgb, mask),
            obj,
            register_config,
            extra=[np.array(extra)] if extra is not None else None,
        )
        if found is None:
            raise InputError(
                segment / "masks" / f"{obj.name}.png", "the mask has no valid depth to register from"
            )
        X_WO = first.X_WC @ found.X_CO
        trackers[role] = _make_tracker(params, obj, X_WO, register_config, role)
        report["objects"][role] = {
            "object": obj.name,
            "registration_s": round(time.perf_counter() - started, 3),
            "registration_score": round(found.score, 4),
            "registration_depth_fit": round(found.depth_fit, 4),
            "registration_silhouette": round(found.silhouette, 4),
            "hypotheses": found.hypotheses,
        }
    rows, masks, seconds = [], {role: [] for role in objects}, dict.fromkeys(objects, 0.0)
    statuses = {role: None for role in objects}
    turned_back = dict.fromkeys(objects, 0)
    templates: dict[str, ObjectTemplate] = {}
    previous: dict = {}
    # The target first: it is usually the larger and the stiller, and its fresh render then serves as the
    # source's occluder, where the other order renders it again at its last pose.
    order = sorted(trackers, key=lambda role: role != "target")
    for frame in progress.track(capture.frames(), total=len(capture), unit="frames"):
        obs = Observation(frame.depth, frame.K, frame.rgb)
        steps = {}
        for role in order:
            tracker = trackers[role]
            started = time.perf_counter()  # what each object's tracking costs, its occluders included
            if params.method == "render-compare":
                obs.occluder = _occluder(objects, role, steps, previous, frame)

            def find(role=role, frame=frame):
                if role not in templates:
                    templates[role] = ObjectTemplate.from_mesh(objects[role].name, objects[role].mesh)
                detection = redetect(frame.rgb, frame.depth, frame.K, templates[role])
                return None if detection is None else detection.mask

            step = tracker.step(obs, frame.X_WC, find)
            seconds[role] += time.perf_counter() - started
            if step.retract:
                _take_back(rows, role, *step.retract)
            if step.turn_back:
                _turn_back(rows, masks[role], role, objects[role], frame.K, capture.size, *step.turn_back)
                turned_back[role] += step.turn_back[0]
                viz.log_text(
                    rec, f"status/{objects[role].name}",
                    f"frame {frame.index}: turned about its axis, and the {step.turn_back[0]} frames before",
                    static=False,
                )  # fmt: skip
            steps[role] = step
            rows.append(_row(frame, role, objects[role].name, step))
            masks[role].append(np.packbits(step.rendered > 0, axis=-1))
        _log(rec, frame, objects, steps, statuses, params.log_every)
        previous = steps
    _write(out_dir, rows, masks, objects, capture)
    for role in objects:
        statuses_role = [r["status"] for r in rows if r["role"] == role]
        report["objects"][role].update(
            frames=len(statuses_role),
            lost_frames=statuses_role.count(LOST),
            reinits=statuses_role.count(REINIT),
            tracking_fps=round(len(capture) / max(seconds[role], 1e-9), 1),
            mean_confidence=round(float(np.mean([r["confidence"] for r in rows if r["role"] == role])), 4),
            turned_back_frames=turned_back[role],
        )
    (out_dir / "track.json").write_text(json.dumps(report, indent=2))


def _occluder(objects: dict, role: str, steps: dict, previous: dict, frame) -> np.ndarray | None:
    """Rendered depth (H, W) of the other objects where they are tracked, at this frame's pose when it is
    known already and at the last one otherwise, so each object knows what hides it (0 = nothing)."""
    depth = None
    for other, obj in objects.items():
        if other == role:
            continue
        if other in steps:
            rendered = steps[other].rendered if steps[other].status != LOST else None
        elif other in previous and previous[other].status != LOST:
            X_CO = invert(frame.X_WC) @ previous[other].X_WO
            rendered = obj.render_in_image(frame.K, X_CO, (frame.depth.shape[1], frame.depth.shape[0]))
        else:
            rendered = None
        if rendered is not None:
            depth = rendered if depth is None else nearest_depth(depth, rendered)
    return depth


def _check_units(obj: TrackedObject, frame, mask: np.ndarray, where: Path) -> None:
    """A mesh in millimetres (or one far from the object's size) cannot be registered: say so."""
    points = backproject(frame.K, frame.depth, mask)
    if len(points) < 20:
        raise InputError(where, "the mask has no valid depth to register from")
    lo, hi = np.percentile(points, [5, 95], axis=0)
    seen = float(np.linalg.norm(hi - lo))
    if not 0.2 < obj.diameter / max(seen, 1e-6) < 5.0:
        raise InputError(
            where,
            f"mesh {obj.name} is {obj.diameter:.3g} m across but the masked object is about {seen:.3g} m: "
            "check the mesh's units",
        )


def _make_tracker(
    params: Params, obj: TrackedObject, X_WO: np.ndarray, register_config: RegisterConfig, role: str
):
    if params.method == "icp":
        return IcpTracker(obj, X_WO)
    if params.method == "point-tracking":
        return PointTracker(obj, X_WO)
    config = TrackConfig(lose=params.lose, recover=params.recover, register=register_config)
    return ObjectTracker(obj, X_WO, for_role(config, obj, role))


def _take_back(rows: list[dict], role: str, count: int, X_WO: np.ndarray) -> None:
    """Put the last `count` rows of a role at the world pose X_WO, no longer carried: they followed a
    hand that had let go."""
    mine = [r for r in rows if r["role"] == role][-count:] if count > 0 else []
    for row in mine:
        X_WC = _pose_of(row, "w") @ invert(_pose_of(row, ""))
        _set_poses(row, invert(X_WC) @ X_WO, X_WO)
        row["carried"] = False


def _turn_back(
    rows: list[dict],
    masks: list,
    role: str,
    obj: TrackedObject,
    K: np.ndarray,
    size: tuple[int, int],
    count: int,
    X_OT: np.ndarray,
) -> None:
    """Turn the object in the last `count` rows of a role by X_OT (object frame) and render their masks
    again: those frames tracked it turned the wrong way about its near-symmetry axis."""
    mine = [r for r in rows if r["role"] == role][-count:]
    for row, k in zip(mine, range(len(masks) - len(mine), len(masks)), strict=True):
        X_CO = _pose_of(row, "") @ X_OT
        _set_poses(row, X_CO, _pose_of(row, "w") @ X_OT)
        rendered = obj.render_in_image(K, X_CO, size)
        masks[k] = np.packbits(rendered > 0, axis=-1)


def _set_poses(row: dict, X_CO: np.ndarray, X_WO: np.ndarray) -> None:
    """Write a row's camera-frame and world poses (quaternion and translation columns)."""
    q, t = pose_to_quat(X_CO)
    wq, wt = pose_to_quat(X_WO)
    row.update(zip(POSE_COLUMNS, [*t, *q], strict=True))
    row.update(zip(("w" + c for c in POSE_COLUMNS), [*wt, *wq], strict=True))


def _pose_of(row: dict, prefix: str) -> np.ndarray:
    return pose_from_quat(
        np.array([row[prefix + c] for c in POSE_COLUMNS[3:]]),
        np.array([row[prefix + c] for c in POSE_COLUMNS[:3]]),
    )


def _row(frame, role: str, name: str, step) -> dict:
    row = {"frame_index": frame.index, "timestamp": frame.timestamp, "role": role, "object": name}
    _set_poses(row, step.X_CO, step.X_WO)
    row.update(confidence=float(step.confidence), status=step.status, carried=bool(step.carried))
    return row


def _write(out_dir: Path, rows: list[dict], masks: dict, objects: dict, capture: Capture) -> None:
    """tracks.parquet (columns in docs/architecture.md) and the rendered masks, bit-packed per object."""
    schema = pa.schema(
        [
            ("frame_index", pa.int32()),
            ("timestamp", pa.float64()),
            ("role", pa.string()),
            ("object", pa.string()),
        ]
        + [(c, pa.float64()) for c in POSE_COLUMNS]
        + [("w" + c, pa.float64()) for c in POSE_COLUMNS]
        + [("confidence", pa.float32()), ("status", pa.string()), ("carried", pa.bool_())]
    )
    table = pa.Table.from_pylist(rows, schema=schema)
    pq.write_table(table, out_dir / "tracks.parquet")
    (out_dir / "masks").mkdir()
    w, h = capture.size
    for role, packed in masks.items():
        np.savez_compressed(
            out_dir / "masks" / f"{objects[role].name}.npz", packed=np.stack(packed), width=w, height=h
        )


def load_masks(path: Path) -> np.ndarray:
    """The rendered masks (N, H, W) bool of one object, as the track stage wrote them."""
    with np.load(path) as data:
        return np.unpackbits(data["packed"], axis=-1, count=int(data["width"])).astype(bool)


def _log(rec, frame, objects: dict, steps: dict, statuses: dict, every: int) -> None:
    rec.set_frame(frame.index, frame.timestamp)
    colours = {"source": np.array([255, 80, 40]), "target": np.array([40, 160, 255])}
    for role, step in steps.items():
        name = objects[role].name
        viz.log_pose(rec, f"world/{name}", step.X_WO)
        viz.log_scalar(rec, f"confidence/{name}", step.confidence)
        if step.status != statuses[role]:
            viz.log_text(rec, f"status/{name}", f"frame {frame.index}: {name} {step.status}", static=False)
            statuses[role] = step.status
    if frame.index % max(every, 1) == 0:
        overlay = frame.rgb.astype(np.float32)
        for role, step in steps.items():
            inside = step.rendered > 0
            overlay[inside] = 0.45 * overlay[inside] + 0.55 * colours.get(role, np.array([255, 255, 0]))
        viz.log_image(rec, "camera/overlay", overlay.astype(np.uint8))
        viz.log_pose(rec, "world/camera", frame.X_WC)
