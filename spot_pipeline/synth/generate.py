"""`spot-pipeline synth`: demos, object scans, meshes, a manifest and ground truth for one task."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from spot_pipeline import progress
from spot_pipeline.camera import intrinsics, scale_intrinsics
from spot_pipeline.geometry import interpolate, invert, make_pose, transform_points
from spot_pipeline.synth.camera_paths import arkit_error, handheld_path, orbit_path
from spot_pipeline.synth.meshes import ObjectModel, footprint_radius, hand_mesh
from spot_pipeline.synth.phone import (
    PhoneCamera,
    blur_and_skew,
    camera_image,
    exposure_windows,
    plan_exposure,
)
from spot_pipeline.synth.render import (
    DISTRACTOR,
    HAND,
    INSTANCE_NAMES,
    SKIN,
    SOURCE,
    TARGET,
    Environment,
    FrameScene,
    MeshData,
)
from spot_pipeline.synth.sensor import DepthNoise, lidar_depth, rgb_sensor
from spot_pipeline.synth.tasks import plan_demo, task_objects, task_spec
from spot_pipeline.synth.writers import make_writer

FORMATS = ("stray", "r3d", "folder")
REALISM = ("none", "phone")
METER_SIZE = (48, 36)  # what auto exposure looks at: the mean of a small image
METER_RATE_HZ = 10.0  # how often it looks
# iPhone wide camera: about 67° horizontal field of view.
FOCAL_OVER_WIDTH = 0.755


@dataclass
class SynthConfig:
    """What to generate."""

    task: str
    demos: int = 3
    seed: int = 0
    fmt: str = "stray"
    rgb_size: tuple[int, int] = (640, 480)  # the apps write 1920×1440; slower to render
    depth_size: tuple[int, int] = (256, 192)
    fps: float = 30.0
    duration: float | None = None  # seconds per demo; None: the task's natural pace
    scan_frames: int = 150
    static_camera: bool = False
    objects: str = "scan"  # the manifest gives objects as scan captures or as mesh files
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    drift_m: float = 0.004  # odometry drift reached by the end of a capture (ARKit: a few mm)
    drift_deg: float = 0.25
    slip: tuple[float, float, float] | None = (
        None  # (share of the held phase, degrees, metres): the source jumps in the hand
    )
    look_away: tuple[float, int] | None = (
        None  # (share of the demo, frames): the phone turns away from the scene
    )
    rrd: bool = False
    # "phone": auto exposure and white balance, highlights, textures, motion blur, rolling shutter,
    # the apps' video bitrates, LiDAR that smooths edges and loses dark and shiny surfaces,
    # distractors on the table, a hand that wraps the object. "none": the easy case.
    realism: str = "phone"
    distractors: int | None = None  # objects on the table the task does not use; None: 1–2 with phone
    camera: PhoneCamera = field(default_factory=PhoneCamera)

    def __post_init__(self) -> None:
        if self.realism not in REALISM:
            raise ValueError(f"unknown realism {self.realism!r} (choose from {', '.join(REALISM)})")
        if self.realism == "phone" and self.depth_noise == DepthNoise():
            self.depth_noise = DepthNoise.phone()


@dataclass
class CaptureMotion:
    """Everything needed to render one capture, per frame."""

    capture_id: str
    kind: str  # demo or scan
    times: np.ndarray  # (N,)
    X_WTab: np.ndarray  # (4, 4)
    X_WC: np.ndarray  # (N, 4, 4) true camera poses, OpenCV axes
    X_WC_reported: np.ndarray  # (N, 4, 4) what the phone's odometry reports
    objects: dict[int, tuple[ObjectModel, np.ndarray]]  # instance id → (model, X_WO (N, 4, 4))
    hand: np.ndarray | None = None  # (N, 4, 4) X_WH
    hand_visible: np.ndarray | None = None
    X_SH: np.ndarray | None = None  # (4, 4) the hand in the source frame while it holds it
    info: dict = field(default_factory=dict)


def _table_pose(rng: np.random.Generator) -> np.ndarray:
    """A table top in ARKit's world (+Y up), in front of where the phone started."""
    table_z_up = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # table z → world +Y
    yaw = Rotation.from_rotvec([0, rng.uniform(-np.pi, np.pi), 0]).as_matrix()
    position = [rng.uniform(-0.2, 0.2), rng.uniform(-0.5, -0.3), rng.uniform(-0.7, -0.4)]
    return make_pose(yaw @ table_z_up, position)


def _intrinsics(config: SynthConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    w, h = config.rgb_size
    f = FOCAL_OVER_WIDTH * w * rng.uniform(0.98, 1.02)
    K_rgb = intrinsics(f, f, (w - 1) / 2 + rng.uniform(-3, 3), (h - 1) / 2 + rng.uniform(-3, 3))
    return K_rgb, scale_intrinsics(K_rgb, config.rgb_size, config.depth_size)


def demo_motion(
    config: SynthConfig, index: int, source: ObjectModel, target: ObjectModel, rng: np.random.Generator
) -> CaptureMotion:
    """Sample a demonstration: the task's motion placed on a table, seen by a held phone."""
    task = task_spec(config.task)
    motion = plan_demo(task, source, target, rng, config.fps, config.duration)
    X_WTab = _table_pose(rng)
    X_WT = X_WTab @ motion.X_TabT
    n = len(motion.times)
    X_WS = X_WT @ motion.X_TS
    centre_Tab = (motion.X_TabT[:3, 3] + (motion.X_TabT @ motion.X_TS[0])[:3, 3]) / 2 + [0, 0, 0.07]
    centre = (X_WTab @ np.r_[centre_Tab, 1])[:3]
    extra = 0.15 if task.target == "oven" else 0.0
    X_WC = handheld_path(
        rng,
        motion.times,
        centre,
        X_WTab,
        rng.uniform(0.45, 0.7) + extra,
        -np.pi / 2 + rng.uniform(-0.5, 0.5),
        np.radians(rng.uniform(30, 50)),
        config.fps,
        static=config.static_camera,
    )
    X_WS, info = _slip(config, motion, X_WS, X_WT, rng)
    X_WC = _look_away(config, X_WC)
    objects = {SOURCE: (source, X_WS), TARGET: (target, np.repeat(X_WT[None], n, axis=0))}
    objects.update(_distractors(config, rng, X_WTab, X_WC[0], objects, X_WT @ motion.X_TH))
    return CaptureMotion(
        capture_id=f"demo_{index:03d}",
        kind="demo",
        times=motion.times,
        X_WTab=X_WTab,
        X_WC=X_WC,
        X_WC_reported=arkit_error(rng, motion.times, config.drift_m, np.radians(config.drift_deg)) @ X_WC,
        objects=objects,
        hand=X_WT @ motion.X_TH,
        hand_visible=motion.hand_visible,
        X_SH=invert(motion.X_TS[motion.grasp_frame]) @ motion.X_TH[motion.grasp_frame],
        info={
            "grasp_frame": motion.grasp_frame,
            "release_frame": motion.release_frame,
            "segments": motion.segments,
            "constraints": task.constraints(source, target),
            "X_TS": invert(X_WT) @ X_WS,
            **info,
        },
    )


def _distractors(config: SynthConfig, rng, X_WTab, X_WC0, objects: dict, X_WH: np.ndarray) -> dict:
    """Distractor objects placed clear of the target, the source's path and the hand's (phone realism)."""
    count = config.distractors
    if count is None:
        count = int(rng.integers(1, 3)) if config.realism == "phone" else 0
    if count <= 0:
        return {}
    from spot_pipeline.synth.distractors import place_distractors

    X_TabW = invert(X_WTab)
    keep_out = []
    for model, X_WO in objects.values():
        radius = footprint_radius(model.mesh)
        for X in X_WO[:: max(len(X_WO) // 40, 1)]:
            keep_out.append((transform_points(X_TabW @ X, np.zeros((1, 3)))[0, :2], radius))
    for X in X_WH[:: max(len(X_WH) // 40, 1)]:
        keep_out.append((transform_points(X_TabW @ X, np.zeros((1, 3)))[0, :2], 0.06))
    K_rgb, _ = _intrinsics(config, np.random.default_rng(0))
    placed = place_distractors(rng, count, X_WTab, keep_out, X_WC0, K_rgb, config.rgb_size)
    n = len(next(iter(objects.values()))[1])
    return {DISTRACTOR + k: (model, np.repeat(X[None], n, axis=0)) for k, (model, X) in enumerate(placed)}


def _slip(config: SynthConfig, motion, X_WS: np.ndarray, X_WT: np.ndarray, rng: np.random.Generator):
    """The source jumps in the hand (rotation about a horizontal axis and a shift) and stays jumped."""
    if config.slip is None:
        return X_WS, {}
    share, degrees, metres = config.slip
    frame = int(motion.grasp_frame + share * (motion.release_frame - motion.grasp_frame))
    axis = np.array([*rng.normal(size=2), 0.0])
    direction = rng.normal(size=3)
    offset = make_pose(
        Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(degrees)).as_matrix(),
        direction / np.linalg.norm(direction) * metres,
    )
    out = X_WS.copy()
    out[frame:] = X_WS[frame:] @ offset
    return out, {"slip_frame": frame}


def _look_away(config: SynthConfig, X_WC: np.ndarray) -> np.ndarray:
    """The phone turns 80° away and back (3 frames each way), so the scene leaves the view for a while."""
    if config.look_away is None:
        return X_WC
    share, frames = config.look_away
    start = int(share * len(X_WC))
    profile = np.r_[np.linspace(0, 1, 4)[1:], np.ones(frames), np.linspace(1, 0, 4)[:-1]]
    out = X_WC.copy()
    for k, s in enumerate(profile):
        i = start + k
        if i < len(out):
            out[i, :3, :3] = X_WC[i, :3, :3] @ Rotation.from_rotvec([0, np.radians(80) * s, 0]).as_matrix()
    return out


def scan_motion(config: SynthConfig, model: ObjectModel, rng: np.random.Generator) -> CaptureMotion:
    """An object scan: the object alone on a table, the phone orbiting it."""
    times = np.arange(config.scan_frames) / config.fps
    X_WTab = _table_pose(rng)
    X_TabO = make_pose(
        Rotation.from_rotvec([0, 0, rng.uniform(-np.pi, np.pi)]).as_matrix(),
        [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0],
    )
    X_WO = X_WTab @ X_TabO
    size = float(np.max(model.mesh.extents))
    centre = (X_WO @ np.array([0, 0, model.mesh.bounds[1, 2] / 2, 1]))[:3]
    X_WC = orbit_path(rng, times, centre, X_WTab, max(0.3, 1.9 * size + 0.12), config.fps)
    n = len(times)
    return CaptureMotion(
        capture_id=f"{model.name}_scan",
        kind="scan",
        times=times,
        X_WTab=X_WTab,
        X_WC=X_WC,
        X_WC_reported=arkit_error(rng, times, config.drift_m, np.radians(config.drift_deg)) @ X_WC,
        objects={SOURCE: (model, np.repeat(X_WO[None], n, axis=0))},
    )


class CaptureRenderer:
    """Renders the frames of one capture: RGB, sensor depth, confidence and instance masks."""

    def __init__(self, config: SynthConfig, motion: CaptureMotion, rng: np.random.Generator) -> None:
        self.config, self.motion = config, motion
        self.K_rgb, self.K_depth = _intrinsics(config, rng)
        self.seed = int(rng.integers(1 << 62))
        self.env = Environment(motion.X_WTab, seed=int(rng.integers(1 << 30)))
        self.phone = config.realism == "phone"
        if self.phone:
            self.meshes = {i: MeshData.from_model(model) for i, (model, _) in motion.objects.items()}
        else:
            self.meshes = {i: MeshData.from_trimesh(model.mesh) for i, (model, _) in motion.objects.items()}
        self.hand = self._hand_mesh() if motion.hand is not None else None
        if self.phone:
            n = len(motion.times)
            metered = np.unique(np.r_[np.arange(0, n, max(round(config.fps / METER_RATE_HZ), 1)), n - 1])
            readings = np.stack([self._meter(int(i)) for i in metered])
            meter = np.stack([np.interp(np.arange(n), metered, readings[:, c]) for c in range(3)], axis=1)
            self.exposure = plan_exposure(
                meter, config.fps, np.random.default_rng([self.seed, 1]), config.camera
            )
            self.windows = exposure_windows(
                config.rgb_size[1], self.exposure.shutter_s, config.camera.readout_s
            )

    def _hand_mesh(self) -> MeshData:
        """The old free hand for the easy case; with phone realism a hand and forearm that wrap the source."""
        if not self.phone or self.motion.X_SH is None:
            return MeshData.from_trimesh(hand_mesh())
        from spot_pipeline.synth.hand import grasp_hand_mesh

        source = self.motion.objects[SOURCE][0].mesh
        return MeshData.from_trimesh(
            grasp_hand_mesh(source, self.motion.X_SH, seed=self.seed % (1 << 30)), SKIN
        )

    def _scene(self, i: int, t: float | None = None) -> FrameScene:
        """The scene of frame i, or at time t within frame i's exposure (poses interpolated)."""
        motion = self.motion
        objects = [
            (inst, self.meshes[inst], _pose_at(X_WO, motion.times, i, t))
            for inst, (_, X_WO) in motion.objects.items()
        ]
        if self.hand is not None and motion.hand_visible[i]:
            objects.append((HAND, self.hand, _pose_at(motion.hand, motion.times, i, t)))
        return FrameScene(self.env, objects)

    def _meter(self, i: int) -> np.ndarray:
        """The mean linear radiance (3,) a small image of frame i sees: what auto exposure follows."""
        size = METER_SIZE
        K = scale_intrinsics(self.K_rgb, self.config.rgb_size, size)
        return (
            self._scene(i).cast(K, *size, self.motion.X_WC[i], shade="phone").rgb.reshape(-1, 3).mean(axis=0)
        )

    def render(self, i: int) -> tuple[np.ndarray, ...]:
        """Frame i: RGB (H, W, 3) uint8, depth (h, w) m, confidence (h, w), masks at both sizes."""
        motion, config = self.motion, self.config
        rng = np.random.default_rng([self.seed, i])  # per frame: any frame can be made alone
        if self.phone:
            return self._render_phone(i, rng)
        scene = self._scene(i)
        view = scene.cast(self.K_rgb, *config.rgb_size, motion.X_WC[i], shade=True)
        rgb = rgb_sensor(view.rgb, rng)
        depth, confidence = lidar_depth(view.depth, config.depth_size, rng, config.depth_noise)
        labels = scene.cast(self.K_depth, *config.depth_size, motion.X_WC[i], shade=False)
        return rgb, depth, confidence, labels.instance, view.instance

    def _sample_motion(self, i: int, t: float) -> dict[int, np.ndarray]:
        """Per instance, the map from frame i's camera at its time into the camera at time t."""
        motion = self.motion
        X_CtW = invert(_pose_at(motion.X_WC, motion.times, i, t))
        X_WCi = motion.X_WC[i]
        out = {-1: X_CtW @ X_WCi}
        tracks = {inst: X_WO for inst, (_, X_WO) in motion.objects.items()}
        if motion.hand is not None:
            tracks[HAND] = motion.hand
        for inst, X_WO in tracks.items():
            out[inst] = X_CtW @ _pose_at(X_WO, motion.times, i, t) @ invert(X_WO[i]) @ X_WCi
        return out

    def _render_phone(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """Frame i through the phone: sub-frame samples blended row by row, then the camera and LiDAR."""
        motion, config = self.motion, self.config
        (w, h) = config.rgb_size
        scene = self._scene(i)
        view = scene.cast(self.K_rgb, w, h, motion.X_WC[i], shade="phone")
        offsets, weights = self.windows
        motions = [self._sample_motion(i, float(motion.times[i]) + float(dt)) for dt in offsets]
        radiance = blur_and_skew(view.rgb, view.depth, view.instance, self.K_rgb, motions, weights)
        plan = self.exposure
        rgb = camera_image(
            radiance, plan.exposure[i], plan.white_balance[i], plan.gain[i], rng, config.camera
        )
        depth, confidence = lidar_depth(
            view.depth,
            config.depth_size,
            rng,
            config.depth_noise,
            reflectance=view.reflectance,
            glare=view.glare,
            focal_px=float(self.K_depth[0, 0]),
        )
        labels = scene.cast(self.K_depth, *config.depth_size, motion.X_WC[i], shade=False)
        return rgb, depth, confidence, labels.instance, view.instance


def _pose_at(X: np.ndarray, times: np.ndarray, i: int, t: float | None) -> np.ndarray:
    """Pose of a per-frame trajectory (N, 4, 4) at frame i, or at time t near it (interpolated)."""
    if t is None or len(times) < 2:
        return X[i]
    j = int(np.clip(np.searchsorted(times, t) - 1, 0, len(times) - 2))
    s = float(np.clip((t - times[j]) / (times[j + 1] - times[j]), 0.0, 1.0))
    return interpolate(X[j], X[j + 1], s)


def render_capture(
    config: SynthConfig, motion: CaptureMotion, path: Path, gt_dir: Path, rng: np.random.Generator, rec=None
) -> None:
    """Render and write a capture frame by frame, with its ground truth beside it."""
    renderer = CaptureRenderer(config, motion, rng)
    bits = config.camera.video_bits_per_pixel if config.realism == "phone" else None
    writer = make_writer(config.fmt, path, config.fps, config.rgb_size, config.depth_size, bits)
    for sub in ("masks", "masks_rgb"):
        (gt_dir / sub).mkdir(parents=True, exist_ok=True)
    t0 = float(rng.uniform(100.0, 5000.0))  # the phone's uptime clock
    n = len(motion.times)
    frames = map(renderer.render, range(n))  # streamed: one frame in memory at a time
    for i, (rgb, depth, confidence, labels, labels_rgb) in enumerate(
        progress.track(frames, total=n, unit="frames", description=f"synth {motion.capture_id}")
    ):
        writer.add_frame(
            i, t0 + motion.times[i], rgb, depth, confidence, renderer.K_rgb, motion.X_WC_reported[i]
        )
        cv2.imwrite(str(gt_dir / "masks" / f"{i:06d}.png"), labels)
        cv2.imwrite(str(gt_dir / "masks_rgb" / f"{i:06d}.png"), labels_rgb)
        if rec is not None and i % 5 == 0:
            from spot_pipeline.synth.rerun_log import log_frame

            log_frame(rec, motion, i, renderer.K_rgb, rgb, depth, labels)
    writer.close()
    _write_ground_truth(config, motion, gt_dir, renderer.K_rgb, renderer.K_depth, t0)


def _write_ground_truth(config, motion: CaptureMotion, gt_dir: Path, K_rgb, K_depth, t0) -> None:
    X_CW = invert(motion.X_WC)
    arrays = {
        "timestamps": t0 + motion.times,
        "X_WC": motion.X_WC,
        "X_WC_reported": motion.X_WC_reported,
        "X_WTab": motion.X_WTab,
    }
    names, distractors = {}, {}
    for inst, (model, X_WO) in motion.objects.items():
        if inst >= DISTRACTOR:
            role = INSTANCE_NAMES[inst]
            distractors[role] = model.name
        else:
            role = {SOURCE: "source", TARGET: "target"}[inst] if motion.kind == "demo" else "object"
            names[role] = model.name
        arrays[f"X_WO_{role}"] = X_WO
        arrays[f"X_CO_{role}"] = X_CW @ X_WO
    if motion.hand is not None:
        arrays["X_WH"], arrays["hand_visible"] = motion.hand, motion.hand_visible
    extra = dict(motion.info)
    if "X_TS" in extra:
        arrays["X_TS"] = extra.pop("X_TS")
    np.savez_compressed(gt_dir / "poses.npz", **arrays)
    instance_ids = {str(k): v for k, v in INSTANCE_NAMES.items()}
    if motion.kind == "scan":
        instance_ids[str(SOURCE)] = "object"
    info = {
        "capture": motion.capture_id,
        "kind": motion.kind,
        "format": config.fmt,
        "task": config.task,
        "fps": config.fps,
        "frames": len(motion.times),
        "rgb_size": list(config.rgb_size),
        "depth_size": list(config.depth_size),
        "K_rgb": K_rgb.tolist(),
        "K_depth": K_depth.tolist(),
        "objects": names,
        "distractors": distractors,
        "realism": config.realism,
        "instance_ids": instance_ids,
        "depth_noise": {
            "sigma_base_m": config.depth_noise.sigma_base_m,
            "sigma_quad": config.depth_noise.sigma_quad,
        },
        "poses": "poses.npz: X_WC true camera-to-world (OpenCV axes); X_WC_reported as written "
        "to the capture; X_WO_<role> and X_CO_<role> per frame; X_TS source in target",
        **extra,
    }
    (gt_dir / "info.json").write_text(json.dumps(info, indent=2))


def capture_path(out: Path, kind: str, capture_id: str, fmt: str) -> Path:
    """Where a capture goes: demos/<id>/ or scans/<id>/ (a folder, or <id>.r3d)."""
    folder = out / ("demos" if kind == "demo" else "scans")
    return folder / (f"{capture_id}.r3d" if fmt == "r3d" else capture_id)


def write_manifest(config: SynthConfig, out: Path, source: ObjectModel, target: ObjectModel) -> None:
    """A ready spot.yaml for the generated folder."""
    task = task_spec(config.task)
    lines = [f"task: {task.name}", f"description: {task.description}", "objects:"]
    for role, model in (("source", source), ("target", target)):
        symmetry = ", symmetry: z" if model.symmetric_about_z else ""
        if role == "target" and task.target_turn_free and not model.symmetric_about_z:
            symmetry += ", task_symmetry: z"
        if config.objects == "mesh":
            lines.append(
                f"  {role}: {{name: {model.name}, mesh: meshes/{model.name}.ply, units: m{symmetry}}}"
            )
        else:
            scan = capture_path(Path("."), "scan", f"{model.name}_scan", config.fmt).as_posix()
            lines.append(f"  {role}: {{name: {model.name}, scan: {scan}{symmetry}}}")
    if config.demos:
        lines.append("demos: [demos/*]")
    (out / "spot.yaml").write_text("\n".join(lines) + "\n")


def generate(config: SynthConfig, out: Path) -> dict:
    """Write demos, scans, meshes, manifest and ground truth into `out`; deterministic per seed."""
    task_spec(config.task)  # an unknown task fails here, before anything is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    source, target = task_objects(task_spec(config.task))
    (out / "gt" / "meshes").mkdir(parents=True, exist_ok=True)
    for model in (source, target):
        model.mesh.export(out / "gt" / "meshes" / f"{model.name}.ply")
        if config.objects == "mesh":
            (out / "meshes").mkdir(exist_ok=True)
            model.mesh.export(out / "meshes" / f"{model.name}.ply")
    rec = None
    if config.rrd:
        from spot_pipeline.synth.rerun_log import open_synth_recording

        rec = open_synth_recording(out / "synth.rrd")
    seeds = np.random.SeedSequence(config.seed).spawn(config.demos + 2)
    motions = []
    for k, model in enumerate((source, target)):
        if config.objects == "scan":
            motions.append((scan_motion(config, model, np.random.default_rng(seeds[k])), seeds[k]))
    for d in range(config.demos):
        rng = np.random.default_rng(seeds[2 + d])
        motions.append((demo_motion(config, d, source, target, rng), seeds[2 + d]))
    written = []
    for motion, seed in motions:
        path = capture_path(out, motion.kind, motion.capture_id, config.fmt)
        gt_dir = out / "gt" / path.name
        render_capture(config, motion, path, gt_dir, np.random.default_rng(seed.spawn(1)[0]), rec)
        if rec is not None:
            from spot_pipeline.synth.rerun_log import log_capture

            log_capture(rec, motion)
        written.append(str(path.relative_to(out)))
    write_manifest(config, out, source, target)
    if rec is not None:
        rec.close()
    return {"task": config.task, "captures": written, "manifest": str(out / "spot.yaml")}
