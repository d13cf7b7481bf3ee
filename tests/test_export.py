"""Canonicalize → keyframe → export on synthetic demos: the exported trajectory against the truth, the
native tables through pandas, polars and DuckDB, and the LeRobot v3.0 layout key by key."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from spot_pipeline import runner
from spot_pipeline.bench.export import score_episode
from spot_pipeline.bench.meshes import true_frames
from spot_pipeline.cli import app
from spot_pipeline.dataset.native import EPISODE_COLUMNS, FRAME_COLUMNS
from spot_pipeline.errors import InputError
from spot_pipeline.policy.data import dataset_hash
from spot_pipeline.policy.policy import Policy
from spot_pipeline.synth.generate import SynthConfig, generate

SMALL = dict(realism="none", objects="mesh", rgb_size=(320, 240), depth_size=(160, 120), fps=15.0)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, runner.Plan]:
    """Two pour-water demos (hand, handheld phone, noise) through the pipeline, LeRobot layout too."""
    folder = tmp_path_factory.mktemp("export")
    generate(SynthConfig("pour-water", demos=2, seed=3, **SMALL), folder)
    plan = runner.make_plan(folder, overrides={"export": {"format": "lerobot"}})
    outcomes = runner.run_plan(plan)
    assert all(o.error is None for o in outcomes), [str(o.error) for o in outcomes]
    return folder, plan


def test_exported_trajectories_match_the_truth(exported):
    folder, plan = exported
    for capture in ("demo_000", "demo_001"):
        score = score_episode(folder, plan, capture, "pour-water", true_frames(folder, plan))
        assert score["adds_auc"] >= 90.0, score
        assert abs(score["grasp_error_frames"]) <= 3 and abs(score["release_error_frames"]) <= 3, score
        assert score["tilt_error_max_deg"] <= 3.0, score  # level outside the pour zone, as the truth
        assert score["keyframes"] >= 4


def test_native_tables_open_in_pandas_polars_and_duckdb(exported):
    folder, _ = exported
    dataset = folder / "spot-out" / "dataset"
    meta = json.loads((dataset / "dataset.json").read_text())
    assert meta["schema_version"] and meta["fps"] == 15.0 and meta["episodes"] == 2
    assert meta["tasks"][0]["task"] == "pour-water" and set(meta["cache_keys"]) == {"demo_000", "demo_001"}
    frames = pd.read_parquet(dataset / "frames.parquet")
    assert list(frames.columns) == list(FRAME_COLUMNS)
    assert str(frames["episode"].dtype) == "int32" and str(frames["is_keyframe"].dtype) == "bool"
    assert str(frames["tx"].dtype) == "float64" and str(frames["confidence"].dtype) == "float32"
    quaternion = frames[["qx", "qy", "qz", "qw"]].to_numpy()
    assert np.allclose(np.linalg.norm(quaternion, axis=1), 1.0, atol=1e-6)
    episodes = pl.read_parquet(dataset / "episodes.parquet")
    assert episodes.columns == list(EPISODE_COLUMNS)
    assert episodes["length"].sum() == len(frames)
    assert (episodes["grasp_frame"] < episodes["release_frame"]).all()
    counts = duckdb.sql(
        f"SELECT episode, count(*) AS n, sum(is_keyframe::INT) AS k FROM '{dataset / 'frames.parquet'}' "
        "GROUP BY episode ORDER BY episode"
    ).fetchall()
    assert [n for _, n, _ in counts] == episodes["length"].to_list()
    assert all(k >= 2 for _, _, k in counts)
    assert (dataset / "dataset.png").stat().st_size > 10_000
    assert (folder / "spot-out" / "demo_000" / "trajectory.parquet").exists()


def test_lerobot_layout_is_v3(exported):
    folder, _ = exported
    root = folder / "spot-out" / "dataset" / "lerobot"
    info = json.loads((root / "meta" / "info.json").read_text())
    keys = {
        "codebase_version",
        "robot_type",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "data_path",
        "video_path",
        "features",
    }
    assert set(info) == keys and info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["fps"] == 15 and info["total_episodes"] == 2 and info["splits"] == {"train": "0:2"}
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == info["total_frames"]
    for name, feature in info["features"].items():
        assert set(feature) >= {"dtype", "shape", "names"}
        column = data.schema.field(name).type
        if feature["shape"] == [1]:
            assert str(column) == {"float32": "float", "int64": "int64", "bool": "bool"}[feature["dtype"]]
        else:
            assert column.list_size == feature["shape"][0] and str(column.value_type) == "float"
    assert info["features"]["observation.state"]["shape"] == [9]
    columns = data.to_pydict()
    frame_index, episode = np.array(columns["frame_index"]), np.array(columns["episode_index"])
    assert np.allclose(columns["timestamp"], frame_index / info["fps"], atol=1e-5)
    assert np.array_equal(columns["index"], np.arange(data.num_rows))
    episodes = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert episodes["dataset_from_index"][0] == 0 and episodes["dataset_to_index"][-1] == data.num_rows
    for i, (start, stop, length) in enumerate(
        zip(episodes["dataset_from_index"], episodes["dataset_to_index"], episodes["length"], strict=True)
    ):
        assert stop - start == length and (episode[start:stop] == i).all()
        assert frame_index[start] == 0 and frame_index[stop - 1] == length - 1
    assert episodes["tasks"][0] == ["pour water from the kettle into the mug"]
    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0], "task": ["pour water from the kettle into the mug"]}
    assert pd.read_parquet(root / "meta" / "tasks.parquet").index.name == "task"
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert set(stats["observation.state"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}
    assert len(stats["observation.state"]["mean"]) == 9 and stats["timestamp"]["count"] == [data.num_rows]
    # The action is the pose at the next keyframe: the state one keyframe on.
    state, action = np.array(columns["observation.state"]), np.array(columns["action"])
    assert np.allclose(
        action[episodes["dataset_to_index"][0] - 1], state[episodes["dataset_to_index"][0] - 1]
    )


def test_export_command_writes_the_dataset(exported, tmp_path):
    folder, _ = exported
    out = tmp_path / "ds"
    done = subprocess.run(
        [sys.executable, "-m", "spot_pipeline", "export", str(folder), "--out", str(out), "--keyframes-only"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    frames = pq.read_table(out / "frames.parquet").to_pydict()
    assert all(frames["is_keyframe"]) and json.loads((out / "dataset.json").read_text())["keyframes_only"]


TINY_TRAIN = (
    "{steps: 30, batch_size: 32, network: {down_dims: [32, 64, 96], step_embed_dim: 32, obs_hidden: 64}}"
)


TINY_EVALUATE = "{episodes: 1, modes: [oracle], perturbations: [none], max_steps: 3, replay: false}"


def test_a_train_section_adds_the_train_stage(exported):
    folder, _ = exported
    manifest = folder / "spot.yaml"
    original = manifest.read_text()
    overrides = {"export": {"format": "lerobot"}}
    assert all(n.stage.name != "train" for n in runner.make_plan(folder, overrides=overrides).nodes)
    try:
        manifest.write_text(original + f"train: {TINY_TRAIN}\n")
        plan = runner.make_plan(folder, overrides=overrides)
        outcomes = {o.stage: o for o in runner.run_plan(plan)}
        assert outcomes["train"].status == "computed" and outcomes["export"].status == "cached"
        model = folder / "spot-out" / "model"
        report = json.loads((model / "model.json").read_text())
        export_dir = plan.cache.entry_dir("export", plan.node("export", "dataset").key) / "out" / "dataset"
        assert report["dataset_hash"] == dataset_hash([export_dir]) and report["steps"] == 30
        assert report["tasks"] == {"pour-water": "pour water from the kettle into the mug"}
        assert (model / "training.png").stat().st_size > 0 and (model / "rollouts.png").stat().st_size > 0
        policy = Policy.load(model)
        assert policy.meta["dataset_hash"] == report["dataset_hash"]
        future, p_end = policy.predict(np.repeat(np.eye(4)[None], 2, axis=0), "pour-water")
        assert future.shape == (4, 4, 4) and 0.0 <= p_end <= 1.0

        # An evaluate: section adds the closed-loop evaluation of that model, after it.
        manifest.write_text(original + f"train: {TINY_TRAIN}\nevaluate: {TINY_EVALUATE}\n")
        outcomes = {o.stage: o for o in runner.run_plan(runner.make_plan(folder, overrides=overrides))}
        assert outcomes["evaluate"].status == "computed" and outcomes["train"].status == "cached"
        results = json.loads((folder / "spot-out" / "eval" / "results.json").read_text())
        cells = {(c["method"], c["mode"]) for c in results["cells"]}
        assert cells == {("spot", "oracle")}
        assert results["tasks"]["pour-water"]["check"] == "pour"  # told by the demos' tilt
        for cell in results["cells"]:
            assert cell["episodes"] == 1 and sum(cell["failures"].values()) == 1 - cell["success"]
            (episode,) = cell["per_episode"]  # each episode's own verdict, to find the failing scene
            assert episode["episode"] == 0 and episode["success"] == bool(cell["success"])
        assert (folder / "spot-out" / "eval" / "success.png").stat().st_size > 0
        assert len(list((folder / "spot-out" / "eval" / "episodes").rglob("*.rrd"))) == 1
    finally:
        manifest.write_text(original)


def test_train_command(exported, tmp_path):
    folder, _ = exported
    dataset = folder / "spot-out" / "dataset"
    network = TINY_TRAIN[TINY_TRAIN.index("{", 1) : -1]
    command = ["train", str(dataset), "--out", str(tmp_path / "m"), "--set", "train.steps=3"]
    done = CliRunner().invoke(app, [*command, "--set", f"train.network={network}"])  # in-process: quick
    assert done.exit_code == 0, done.output
    assert Policy.load(tmp_path / "m").network.config.down_dims == (32, 64, 96) and "3 steps" in done.output
    unknown = CliRunner().invoke(app, [*command, "--tasks", "fly"])
    assert isinstance(unknown.exception, InputError) and "no task 'fly'" in str(unknown.exception)
    wrong = subprocess.run(
        [sys.executable, "-m", "spot_pipeline", "train", str(tmp_path), "--out", str(tmp_path / "n")],
        capture_output=True,
        text=True,
    )
    assert wrong.returncode == 2 and wrong.stderr.strip().count("\n") == 0
    assert str(tmp_path / "dataset.json") in wrong.stderr
