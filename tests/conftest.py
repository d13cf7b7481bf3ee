"""Shared fixtures: tiny capture folders made on the fly, and the engine's test stages."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import trimesh

from spot_pipeline.bench.cache import write_random_capture

TESTS_DIR = Path(__file__).parent
sys.path.insert(0, str(TESTS_DIR))

ENGINE_STAGES = ["engine_stages.frames", "engine_stages.size", "engine_stages.combine", "engine_stages.total"]


def write_manifest(folder: Path, **extra) -> None:
    """A spot.yaml with a mesh-given source and a scanned target."""
    lines = [
        "task: test-task",
        "description: move the box onto the scanned thing",
        "objects:",
        "  source: {name: box, mesh: meshes/box.ply, units: m}",
        "  target: {name: thing, scan: scans/thing_scan}",
    ]
    lines += [f"{k}: {v}" for k, v in extra.items()]
    (folder / "spot.yaml").write_text("\n".join(lines) + "\n")


def make_capture_folder(folder: Path) -> Path:
    """Two demos, one object scan and one mesh, with a manifest."""
    write_random_capture(folder / "demos" / "demo_a", 5, (8, 6), seed=1)
    write_random_capture(folder / "demos" / "demo_b", 4, (8, 6), seed=2)
    write_random_capture(folder / "scans" / "thing_scan", 3, (8, 6), seed=3)
    (folder / "meshes").mkdir(parents=True)
    trimesh.creation.box((0.1, 0.2, 0.3)).export(folder / "meshes" / "box.ply")
    write_manifest(folder)
    return folder


@pytest.fixture
def capture_folder(tmp_path: Path) -> Path:
    """A fresh capture folder per test."""
    return make_capture_folder(tmp_path / "captures")


@pytest.fixture
def engine_env(monkeypatch) -> dict[str, str]:
    """Environment for CLI subprocesses that run the engine's test stages."""
    monkeypatch.delenv("SPOT_CACHE", raising=False)
    env = dict(os.environ)
    env["SPOT_PIPELINE_STAGES"] = ",".join(ENGINE_STAGES)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS_DIR), env.get("PYTHONPATH", "")])
    env.pop("SPOT_CACHE", None)
    return env


SMALL_SYNTH = dict(
    realism="none", rgb_size=(320, 240), depth_size=(160, 120), fps=10.0, duration=2.0, scan_frames=10
)


@pytest.fixture(scope="session")
def synth_folders(tmp_path_factory) -> dict[str, Path]:
    """The same tiny mug-on-coaster scene (one demo, two short scans) in each writer's format."""
    from spot_pipeline.synth.generate import SynthConfig, generate

    out = {}
    for fmt in ("stray", "r3d", "folder"):
        folder = tmp_path_factory.mktemp(f"synth_{fmt}")
        generate(SynthConfig("mug-on-coaster", demos=1, seed=3, fmt=fmt, **SMALL_SYNTH), folder)
        out[fmt] = folder
    return out


@pytest.fixture(scope="session")
def mug_policy():
    """A tiny policy trained on generator demos of mug-on-coaster, with its training and held-out demos."""
    from policy_fixtures import train_mug_policy

    return train_mug_policy()
