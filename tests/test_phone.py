"""The phone-realism generator: camera, shutter, LiDAR and scene effects, measured on small inputs."""

from __future__ import annotations

import json

import av
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from spot_pipeline.camera import intrinsics
from spot_pipeline.geometry import make_pose
from spot_pipeline.synth.generate import SynthConfig, generate
from spot_pipeline.synth.meshes import GLAZE, MATTE, ObjectModel
from spot_pipeline.synth.phone import (
    PhoneCamera,
    blur_and_skew,
    camera_image,
    exposure_windows,
    plan_exposure,
)
from spot_pipeline.synth.render import DISTRACTOR, HAND, SOURCE, Environment, FrameScene, MeshData
from spot_pipeline.synth.sensor import DepthNoise, lidar_depth
from spot_pipeline.synth.texture import printed_text


def test_exposure_windows_blend_each_row_around_its_own_readout_time():
    shutter, readout, h = 1 / 60, 0.024, 48
    times, weights = exposure_windows(h, shutter, readout)
    assert np.allclose(weights.sum(axis=0), 1.0)
    assert np.any(np.isclose(times, 0.0))
    row_time = times @ weights  # (H,) the mean time each row sees
    expected = np.linspace(-0.5, 0.5, h) * readout
    assert np.abs(row_time - expected).max() < 0.25 * (times[1] - times[0])
    spread = np.sqrt(((times[:, None] - row_time[None]) ** 2 * weights).sum(axis=0))
    assert np.allclose(spread, shutter / np.sqrt(12), rtol=0.35)  # a box of the shutter's length


def test_auto_exposure_follows_a_darker_scene_with_a_lag_and_raises_the_gain():
    fps, n = 30.0, 90
    meter = np.full((n, 3), 0.4)
    meter[30:] = 0.05  # the hand covers the lamp
    plan = plan_exposure(meter, fps, np.random.default_rng(0), PhoneCamera(ae_drift_ev=0.0))
    assert plan.exposure[29] == pytest.approx(0.18 / 0.4, rel=0.01)
    assert plan.exposure[31] < 0.5 * plan.exposure[-1]  # not there yet after one frame
    assert plan.exposure[-1] == pytest.approx(0.18 / 0.05, rel=0.05)  # settled after two seconds
    assert plan.gain[-1] > 4 * plan.gain[0]


def test_sensor_noise_grows_in_the_dark():
    rng = np.random.default_rng(1)
    camera = PhoneCamera()
    flat = np.ones((64, 64, 3), np.float32)
    stds = {}
    for name, level in (("dark", 0.01), ("bright", 0.5)):
        image = camera_image(flat * level, 1.0, np.ones(3), 4.0, rng, camera)
        stds[name] = float(image[8:-8, 8:-8].astype(float).std())
    assert stds["dark"] > 1.5 * stds["bright"]
    assert stds["bright"] > 0.5  # a phone image is never clean


def test_camera_turning_during_the_exposure_blurs_and_skews_a_vertical_edge():
    h, w, f = 60, 80, 80.0
    K = intrinsics(f, f, (w - 1) / 2, (h - 1) / 2)
    radiance = np.zeros((h, w, 3), np.float32)
    radiance[:, w // 2 :] = 1.0
    depth = np.ones((h, w), np.float32)
    instance = np.zeros((h, w), np.uint8)
    speed = np.radians(60.0)  # rad/s about the camera's y axis: a quick pan
    shutter, readout = 1 / 60, 0.03
    times, weights = exposure_windows(h, shutter, readout)
    motions = [{-1: make_pose(Rotation.from_rotvec([0, -speed * t, 0]).as_matrix())} for t in times]
    out = blur_and_skew(radiance, depth, instance, K, motions, weights)[:, :, 0]

    def edge(row):  # sub-pixel column where the row crosses one half
        return float(np.interp(0.5, out[row], np.arange(w)))

    skew = edge(h - 1) - edge(0)
    assert abs(skew) == pytest.approx(f * np.tan(speed * readout), rel=0.25)
    middle = out[h // 2]
    ramp = int(((middle > 0.05) & (middle < 0.95)).sum())
    assert ramp >= round(f * speed * shutter) - 1  # blurred over the pan within the shutter


def test_lidar_loses_dark_surfaces_and_smooths_edges():
    fine = np.full((384, 512), 0.6, np.float32)
    fine[:, 256:] = 0.9  # a step of 30 cm, seen by the phone's 256 × 192 depth map
    rng = np.random.default_rng(2)
    phone = DepthNoise.phone()
    dark = np.full_like(fine, 0.004)
    lost, _ = lidar_depth(
        fine, (256, 192), rng, phone, reflectance=dark, glare=np.zeros_like(fine), focal_px=193
    )
    assert (lost == 0).mean() > 0.8
    bright = np.full_like(fine, 0.3)
    kept, _ = lidar_depth(
        fine, (256, 192), rng, phone, reflectance=bright, glare=np.zeros_like(fine), focal_px=193
    )
    easy, _ = lidar_depth(fine, (256, 192), rng, DepthNoise(dropout_at_edges=0.0, max_holes=0))
    assert (kept > 0).mean() > 0.8

    def between(depth):
        return int(((depth > 0.65) & (depth < 0.85)).sum())

    assert between(kept) > 2 * max(between(easy), 1)  # a ramp across the edge, not a step


def _sphere_scene(material) -> FrameScene:
    sphere = ObjectModel("ball", trimesh.creation.icosphere(4, 0.05))
    sphere.mesh.visual.vertex_colors = np.tile([120, 60, 40, 255], (len(sphere.mesh.vertices), 1))
    data = MeshData.from_trimesh(sphere.mesh, material)
    X_WTab = make_pose(np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]), [0, -0.5, -0.6])
    X_WO = X_WTab @ make_pose(t=[0, 0, 0.05])
    return FrameScene(Environment(X_WTab, seed=3), [(SOURCE, data, X_WO)])


def test_glazed_surfaces_have_highlights_that_matte_ones_lack():
    from spot_pipeline.camera import look_at

    K = intrinsics(200.0, 200.0, 63.5, 47.5)
    ball = np.array([0, -0.45, -0.6])
    peaks = {}
    for name, material in (("matte", MATTE), ("glaze", GLAZE)):
        scene = _sphere_scene(material)
        X_WC = look_at(ball + [0.0, 0.25, 0.25], ball, np.array([0, 1.0, 0]))
        hits = scene.cast(K, 128, 96, X_WC, shade="phone")
        on_ball = hits.instance == SOURCE
        peaks[name] = float(np.percentile(hits.rgb[on_ball].sum(axis=1), 99.5))
    assert peaks["glaze"] > 1.5 * peaks["matte"]


def test_printed_text_is_fine_ink_on_a_label():
    u, v = np.meshgrid(np.linspace(0, 0.05, 400), np.linspace(0, 0.02, 160))
    ink = printed_text(u.ravel(), v.ravel(), seed=4).reshape(u.shape)
    assert 0.15 < ink.mean() < 0.5
    changes = np.abs(np.diff(ink, axis=1)).sum(axis=1).mean() / 0.05  # ink edges per metre along a line
    assert changes > 100  # letters a few millimetres wide, not blotches


def test_a_phone_capture_has_distractors_a_hand_drifting_exposure_and_the_apps_bitrate(tmp_path):
    config = SynthConfig(
        "mug-on-coaster",
        demos=1,
        seed=5,
        objects="mesh",
        rgb_size=(160, 120),
        depth_size=(64, 48),
        duration=3.0,
        distractors=2,
    )
    generate(config, tmp_path)
    info = json.loads((tmp_path / "gt" / "demo_000" / "info.json").read_text())
    assert info["realism"] == "phone" and len(info["distractors"]) == 2
    masks = sorted((tmp_path / "gt" / "demo_000" / "masks").glob("*.png"))
    import cv2

    labels = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in masks])
    assert (labels >= DISTRACTOR).any() and (labels == HAND).any()
    video = tmp_path / "demos" / "demo_000" / "rgb.mp4"
    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    means = np.array([f.mean() for f in frames])
    assert 40 < means.mean() < 200
    bits = video.stat().st_size * 8 / config.duration
    target = config.camera.video_bits_per_pixel * 160 * 120 * config.fps
    assert 0.3 * target < bits < 3 * target
