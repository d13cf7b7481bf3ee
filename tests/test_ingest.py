"""Ingest: every format into the same canonical capture, and one clear line for every bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from spot_pipeline import runner
from spot_pipeline.camera import backproject
from spot_pipeline.capture import Capture
from spot_pipeline.geometry import camera_cv_to_gl, transform_points

CLI = [sys.executable, "-m", "spot_pipeline"]


def make_folder(root: Path, capture: Path, synth_root: Path) -> Path:
    """A capture folder holding one demo and the two (given) meshes."""
    root.mkdir(parents=True)
    (root / "demos").mkdir()
    target = root / "demos" / capture.name
    (shutil.copytree if capture.is_dir() else shutil.copy)(capture, target)
    shutil.copytree(synth_root / "gt" / "meshes", root / "meshes")
    (root / "spot.yaml").write_text(
        "task: mug-on-coaster\nobjects:\n  source: {name: mug, mesh: meshes/mug.ply}\n"
        "  target: {name: coaster, mesh: meshes/coaster.ply}\n"
    )
    return root


def ingest(folder: Path, **params) -> Capture:
    plan = runner.make_plan(folder, overrides={"ingest": params} if params else None, until="ingest")
    outcomes = runner.run_plan(plan)
    assert all(o.status in ("computed", "cached") for o in outcomes), [o.error for o in outcomes]
    node = next(n for n in plan.nodes if n.stage.name == "ingest")
    return Capture(plan.cache.entry_dir("ingest", node.key) / "out")


@pytest.fixture(scope="module")
def ingested(synth_folders, tmp_path_factory) -> dict[str, Capture]:
    """The synthetic demo ingested from its Stray and its Record3D form."""
    out = {}
    for fmt, name in (("stray", "demo_000"), ("r3d", "demo_000.r3d"), ("folder", "demo_000")):
        folder = make_folder(
            tmp_path_factory.mktemp(f"ingest_{fmt}") / "f",
            synth_folders[fmt] / "demos" / name,
            synth_folders[fmt],
        )
        out[fmt] = ingest(folder)
    return out


def test_stray_and_record3d_give_the_same_capture(ingested, synth_folders):
    stray, r3d = ingested["stray"], ingested["r3d"]
    assert len(stray) == len(r3d) == 20
    assert stray.size == r3d.size == (160, 120)
    assert np.allclose(stray.K, r3d.K, atol=1e-6)
    assert np.allclose(stray.K_depth, r3d.K_depth, atol=1e-6)
    assert np.abs(stray.X_WC - r3d.X_WC).max() < 1e-6
    assert np.allclose(stray.timestamps, r3d.timestamps, atol=1e-6)
    for i in (0, 7, 19):
        a, b = stray.frame(i), r3d.frame(i)
        assert np.abs(a.depth - b.depth).max() <= 0.0005 + 1e-6  # within millimetre quantisation
        assert np.array_equal(a.confidence, b.confidence)
        # The RGB differs only by the two codecs (HEVC video vs JPEG stills).
        assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() < 6
    info = json.loads((synth_folders["stray"] / "gt" / "demo_000" / "info.json").read_text())
    assert np.allclose(stray.K[0], info["K_depth"], atol=1e-6)
    # The generator's plain-folder form of the same scene ingests to the same capture too.
    plain = ingested["folder"]
    assert plain.meta["format"] == "folder"
    assert np.allclose(plain.K, stray.K, atol=1e-6) and np.abs(plain.X_WC - stray.X_WC).max() < 1e-6
    assert np.allclose(plain.frame(5).depth, stray.frame(5).depth, atol=1e-6)


def test_poses_and_depth_agree_across_frames(ingested, synth_folders):
    capture = ingested["stray"]
    gt = synth_folders["stray"] / "gt" / "demo_000"
    clouds = []
    for i in (0, len(capture) - 1):
        frame = capture.frame(i)
        instance = cv2.imread(str(gt / "masks" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        static = (instance == 1) | (instance == 3)  # table and target do not move
        clouds.append(transform_points(frame.X_WC, backproject(frame.K, frame.depth, static)))
    distances, _ = cKDTree(clouds[1]).query(clouds[0], distance_upper_bound=0.05)
    distances = distances[np.isfinite(distances)]
    assert len(distances) > 0.5 * len(clouds[0])
    assert np.median(distances) < 0.005


def test_working_resolution_rgb_upsamples_depth_by_nearest(synth_folders, tmp_path):
    folder = make_folder(
        tmp_path / "f", synth_folders["stray"] / "demos" / "demo_000", synth_folders["stray"]
    )
    low = ingest(folder)
    high = ingest(folder, resolution="rgb", min_confidence=0)
    assert high.size == (320, 240) and high.frame(0).rgb.shape == (240, 320, 3)
    assert np.allclose(high.K[0][0, 0], 2 * low.K[0][0, 0])
    raw = cv2.imread(str(folder / "demos/demo_000/depth/000003.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    up = high.frame(3).depth
    assert set(np.unique(up)) <= set(np.unique(raw.astype(np.float32)))  # no invented depths
    assert np.allclose(up[::2, ::2], raw)
    # Confidence filtering: by default confidence-0 depth is dropped.
    conf = cv2.imread(str(folder / "demos/demo_000/confidence/000003.png"), cv2.IMREAD_UNCHANGED)
    assert np.all(low.frame(3).depth[conf == 0] == 0)


def _write_polycam(src: Capture, rgb_frames, root: Path, stray_dir: Path) -> None:
    for sub in ("images", "cameras", "depth", "confidence"):
        (root / "keyframes" / sub).mkdir(parents=True)
    K_rgb = np.loadtxt(stray_dir / "camera_matrix.csv", delimiter=",")
    for i, rgb in enumerate(rgb_frames):
        stem = str(1_000_000 + int(src.timestamps[i] * 1e6))
        cv2.imwrite(
            str(root / "keyframes/images" / f"{stem}.jpg"), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95]
        )
        X_gl = camera_cv_to_gl(src.X_WC[i])
        camera = {
            "fx": K_rgb[0, 0],
            "fy": K_rgb[1, 1],
            "cx": K_rgb[0, 2],
            "cy": K_rgb[1, 2],
            "width": rgb.shape[1],
            "height": rgb.shape[0],
            "blur_score": 100.0,
        }
        camera.update({f"t_{r}{c}": X_gl[r, c] for r in range(3) for c in range(4)})
        (root / "keyframes/cameras" / f"{stem}.json").write_text(json.dumps(camera))
        shutil.copy(stray_dir / "depth" / f"{i:06d}.png", root / "keyframes/depth" / f"{stem}.png")
        conf = cv2.imread(str(stray_dir / "confidence" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(
            str(root / "keyframes/confidence" / f"{stem}.png"),
            (conf.astype(np.uint16) * 127).clip(0, 255).astype(np.uint8),
        )


def _write_plain_folder(src: Capture, rgb_frames, root: Path, stray_dir: Path) -> None:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    K_rgb = np.loadtxt(stray_dir / "camera_matrix.csv", delimiter=",")
    for i, rgb in enumerate(rgb_frames):
        cv2.imwrite(str(root / "rgb" / f"{i:06d}.png"), rgb[:, :, ::-1])
        depth = cv2.imread(str(stray_dir / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), depth)  # millimetres: depth_scale 0.001
    (root / "intrinsics.json").write_text(
        json.dumps(
            {
                "K": K_rgb.tolist(),
                "width": rgb_frames[0].shape[1],
                "height": rgb_frames[0].shape[0],
                "depth_scale": 0.001,
                "fps": 10,
            }
        )
    )
    np.savetxt(root / "poses.txt", src.X_WC.reshape(len(src), 16))


@pytest.mark.parametrize("fmt", ["polycam", "folder"])
def test_polycam_and_plain_folder_match_stray(ingested, synth_folders, tmp_path, fmt):
    stray_dir = synth_folders["stray"] / "demos" / "demo_000"
    video = cv2.VideoCapture(str(stray_dir / "rgb.mp4"))
    rgb_frames = [video.read()[1][:, :, ::-1] for _ in range(20)]
    reference = ingested["stray"]
    capture_dir = tmp_path / "capture"
    (_write_polycam if fmt == "polycam" else _write_plain_folder)(
        reference, rgb_frames, capture_dir, stray_dir
    )
    folder = make_folder(tmp_path / "f", capture_dir, synth_folders["stray"])
    capture = ingest(folder)
    assert capture.meta["format"] == fmt and len(capture) == 20
    assert np.allclose(capture.K, reference.K, atol=1e-6)
    assert np.abs(capture.X_WC - reference.X_WC).max() < 1e-6
    for i in (0, 19):
        valid = reference.frame(i).depth > 0
        assert np.allclose(capture.frame(i).depth[valid], reference.frame(i).depth[valid])
        if fmt == "polycam":
            assert np.array_equal(capture.frame(i).confidence, reference.frame(i).confidence)


# --- bad input -------------------------------------------------------------------------------


def _odometry_rows(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _edit_odometry(capture: Path, edit) -> None:
    lines = _odometry_rows(capture / "odometry.csv")
    (capture / "odometry.csv").write_text("\n".join(edit(lines)) + "\n")


def _set_field(line: str, column: int, value: str) -> str:
    fields = line.split(", ")
    fields[column] = value
    return ", ".join(fields)


def _rewrite_r3d(path: Path, change) -> None:
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    change(members)
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)


def _drop_meta_key(members: dict) -> None:
    meta = json.loads(members["metadata"])
    del meta["poses"]
    members["metadata"] = json.dumps(meta).encode()


STRAY_CASES = {
    "missing file": (lambda c: (c / "camera_matrix.csv").unlink(), "camera_matrix.csv: missing"),
    "frame count mismatch": (
        lambda c: _edit_odometry(c, lambda ls: [*ls, _set_field(_set_field(ls[-1], 1, "30"), 0, "99999.0")]),
        "rgb.mp4: truncated: the video ends after 20 frames but odometry lists frame 30",
    ),
    "non-monotonic timestamps": (
        lambda c: _edit_odometry(c, lambda ls: [ls[0], ls[1], _set_field(ls[2], 0, "1.0"), *ls[3:]]),
        "odometry.csv: timestamps are not increasing at row 2",
    ),
    "NaN pose": (
        lambda c: _edit_odometry(c, lambda ls: [*ls[:4], _set_field(ls[4], 2, "nan"), *ls[5:]]),
        "odometry.csv: frame 3: pose has NaN or infinite values",
    ),
    "non-rigid pose": (
        lambda c: _edit_odometry(c, lambda ls: [*ls[:4], _set_field(ls[4], 8, "3.0"), *ls[5:]]),
        "odometry.csv: frame 3: quaternion is not finite or not unit",
    ),
    "unreadable video": (
        lambda c: (c / "rgb.mp4").write_bytes(b"\x00" * 1000),
        "rgb.mp4: cannot open the video",
    ),
    "truncated video": (
        lambda c: (c / "rgb.mp4").write_bytes((c / "rgb.mp4").read_bytes()[:3000]),
        "rgb.mp4:",
    ),
    "wrong image size": (
        lambda c: cv2.imwrite(str(c / "depth" / "000002.png"), np.zeros((10, 10), np.uint16)),
        "depth/000002.png: depth image is 10x10, expected 160x120",
    ),
    "bad header": (
        lambda c: _edit_odometry(c, lambda ls: ["time, frame, x, y, z, qx, qy, qz, qw", *ls[1:]]),
        "odometry.csv: header lacks column(s) timestamp",
    ),
}
R3D_CASES = {
    "corrupt zip": (
        lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
        "demo_000.r3d: not a valid .r3d file",
    ),
    "missing metadata keys": (
        lambda p: _rewrite_r3d(p, _drop_meta_key),
        "demo_000.r3d:metadata: missing key(s) poses",
    ),
    "missing depth member": (
        lambda p: _rewrite_r3d(p, lambda m: m.pop("rgbd/4.depth")),
        "demo_000.r3d:rgbd/4.depth: missing",
    ),
    "bad depth data": (
        lambda p: _rewrite_r3d(p, lambda m: m.__setitem__("rgbd/4.depth", b"junk")),
        "demo_000.r3d:rgbd/4.depth: cannot decode 160x120 float32 depth",
    ),
}


def _run_cli(folder: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "run", str(folder), *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", list(STRAY_CASES) + list(R3D_CASES))
def test_bad_capture_is_one_line_exit_2_and_nothing_cached(synth_folders, tmp_path, case):
    fmt, name = ("stray", "demo_000") if case in STRAY_CASES else ("r3d", "demo_000.r3d")
    breaker, expected = {**STRAY_CASES, **R3D_CASES}[case]
    folder = make_folder(tmp_path / "f", synth_folders[fmt] / "demos" / name, synth_folders[fmt])
    breaker(folder / "demos" / name)
    result = _run_cli(folder)
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert expected in lines[0]
    assert not list((folder / ".spot-cache").glob("ingest/*/*"))


def test_skip_bad_frames_drops_and_reports_them(synth_folders, tmp_path):
    folder = make_folder(
        tmp_path / "f", synth_folders["stray"] / "demos" / "demo_000", synth_folders["stray"]
    )
    capture_dir = folder / "demos" / "demo_000"
    (capture_dir / "depth" / "000005.png").unlink()
    _edit_odometry(capture_dir, lambda ls: [*ls[:9], _set_field(ls[9], 2, "nan"), *ls[10:]])
    assert _run_cli(folder).returncode == 2
    capture = ingest(folder, skip_bad_frames=True)
    assert len(capture) == 18
    assert [d["frame"] for d in capture.meta["dropped"]] == [5, 8]
    assert "000005.png" in capture.meta["dropped"][0]["problem"]
    assert list(capture.source_index[:7]) == [0, 1, 2, 3, 4, 6, 7]


def test_skipped_frame_numbers_are_matched_by_frame_column(synth_folders, tmp_path):
    folder = make_folder(
        tmp_path / "f", synth_folders["stray"] / "demos" / "demo_000", synth_folders["stray"]
    )
    capture_dir = folder / "demos" / "demo_000"
    # The app may skip frames: drop odometry rows 3 and 4; video frames 3 and 4 are then unused.
    _edit_odometry(capture_dir, lambda ls: [ls[0], *ls[1:4], *ls[6:]])
    capture = ingest(folder)
    reference = ingest(
        make_folder(tmp_path / "g", synth_folders["stray"] / "demos" / "demo_000", synth_folders["stray"])
    )
    assert list(capture.source_index[:4]) == [0, 1, 2, 5]
    assert np.array_equal(capture.frame(3).depth, reference.frame(5).depth)
    assert np.array_equal(capture.frame(3).rgb, reference.frame(5).rgb)


def test_ingest_recording_has_cameras_images_and_fused_cloud(ingested, synth_folders, tmp_path):
    from rerun.chunk import RrdReader

    recording = Path(ingested["stray"].root).parent / "rerun.rrd"
    rows: dict[str, int] = {}
    for chunk in RrdReader(recording).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/demo_000/ingest/world/camera/rgb"] == 2  # frames 0 and 10 (every 10th)
    assert rows["/demo_000/ingest/world/camera/depth"] == 2
    assert "/demo_000/ingest/world/fused" in rows and "/demo_000/ingest/world/camera_path" in rows


def test_stray_variants_15_column_odometry_npy_depth_and_imu(synth_folders, tmp_path):
    folder = make_folder(
        tmp_path / "f", synth_folders["stray"] / "demos" / "demo_000", synth_folders["stray"]
    )
    capture_dir = folder / "demos" / "demo_000"
    reference = ingest(make_folder(tmp_path / "g", capture_dir, synth_folders["stray"]))
    K = np.loadtxt(capture_dir / "camera_matrix.csv", delimiter=",")
    lines = _odometry_rows(capture_dir / "odometry.csv")
    header = lines[0] + ", fx, fy, cx, cy, distortion_center_x, distortion_center_y"
    # newer app versions: per-frame intrinsics (here the focal length grows frame by frame)
    rows = [
        f"{line}, {K[0, 0] + i}, {K[1, 1] + i}, {K[0, 2]}, {K[1, 2]}, , " for i, line in enumerate(lines[1:])
    ]
    (capture_dir / "odometry.csv").write_text("\n".join([header, *rows]) + "\n")
    # older app versions: depth as uint16 millimetre .npy
    for png in sorted((capture_dir / "depth").glob("*.png")):
        np.save(png.with_suffix(".npy"), cv2.imread(str(png), cv2.IMREAD_UNCHANGED))
        png.unlink()
    (capture_dir / "imu.csv").write_text(
        "timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z\n"
        "1.0, 0.0, -1.0, 0.0, 0.01, 0.0, 0.0\n1.01, 0.0, -1.0, 0.0, 0.02, 0.0, 0.0\n"
    )
    capture = ingest(folder)
    assert np.isclose(capture.K_rgb[7][0, 0], K[0, 0] + 7)
    assert np.isclose(capture.K[7][0, 0], (K[0, 0] + 7) * 0.5)
    assert np.array_equal(capture.frame(4).depth, reference.frame(4).depth)
    imu = np.load(Path(capture.root) / "imu.npy")
    assert imu.shape == (2, 7) and imu[1, 4] == pytest.approx(0.02)


def test_polycam_prefers_corrected_cameras(ingested, synth_folders, tmp_path):
    stray_dir = synth_folders["stray"] / "demos" / "demo_000"
    video = cv2.VideoCapture(str(stray_dir / "rgb.mp4"))
    rgb_frames = [video.read()[1][:, :, ::-1] for _ in range(20)]
    capture_dir = tmp_path / "capture"
    _write_polycam(ingested["stray"], rgb_frames, capture_dir, stray_dir)
    keyframes = capture_dir / "keyframes"
    shutil.copytree(keyframes / "images", keyframes / "corrected_images")
    shutil.copytree(keyframes / "cameras", keyframes / "corrected_cameras")
    for path in (keyframes / "corrected_cameras").glob("*.json"):
        camera = json.loads(path.read_text())
        camera["t_03"] += 0.01  # the corrected pose is 1 cm off the raw one
        path.write_text(json.dumps(camera))
    capture = ingest(make_folder(tmp_path / "f", capture_dir, synth_folders["stray"]))
    shift = capture.X_WC[:, 0, 3] - ingested["stray"].X_WC[:, 0, 3]
    assert np.allclose(shift, 0.01, atol=1e-6)


def test_record3d_with_rgbd_video(ingested, synth_folders, tmp_path):
    import av

    source = synth_folders["r3d"] / "demos" / "demo_000.r3d"
    video_path = tmp_path / "rgbd.mp4"
    with zipfile.ZipFile(source) as z:
        members = {n: z.read(n) for n in z.namelist()}
    container = av.open(str(video_path), "w")
    stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=10)
    stream.width, stream.height, stream.pix_fmt = 320, 240, "yuv420p"
    for i in range(20):
        rgb = cv2.imdecode(np.frombuffer(members.pop(f"rgbd/{i}.jpg"), np.uint8), cv2.IMREAD_COLOR)[
            :, :, ::-1
        ]
        for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    members["rgbd.mp4"] = video_path.read_bytes()
    target = tmp_path / "capture" / "demo_000.r3d"
    target.parent.mkdir()
    with zipfile.ZipFile(target, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    capture = ingest(make_folder(tmp_path / "f", target, synth_folders["r3d"]))
    assert len(capture) == 20
    assert np.abs(capture.X_WC - ingested["r3d"].X_WC).max() < 1e-9
    assert np.abs(capture.frame(10).rgb.astype(int) - ingested["r3d"].frame(10).rgb.astype(int)).mean() < 6
