"""The command line as a user meets it: exit codes, one-line errors, kills and races."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

CLI = [sys.executable, "-m", "spot_pipeline"]


def spot(*args, env, timeout=120, check=True) -> subprocess.CompletedProcess:
    result = subprocess.run([*CLI, *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        raise AssertionError(f"exit {result.returncode}: {result.stdout}\n{result.stderr}")
    return result


def entries(cache: Path, stage: str) -> list[Path]:
    return sorted(p for p in (cache / stage).glob("*/*") if p.is_dir())


def error_line(result) -> str:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


@pytest.mark.parametrize(
    "case, expected",
    [
        ("missing", "folder does not exist"),
        ("no_manifest", "no spot.yaml manifest"),
        ("bad_yaml", "not valid YAML at line"),
        ("bad_key", "objects.source.units: must be one of m, cm, mm"),
        ("missing_mesh", "objects.source.mesh: file meshes/nope.obj not found"),
        ("unknown_param", "combine.nosuch: unknown parameter"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capture_folder, engine_env, case, expected):
    folder = capture_folder
    manifest = folder / "spot.yaml"
    args = []
    if case == "missing":
        folder = folder / "nowhere"
    elif case == "no_manifest":
        manifest.unlink()
    elif case == "bad_yaml":
        manifest.write_text("task: [unclosed\n")
    elif case == "bad_key":
        manifest.write_text(manifest.read_text().replace("units: m", "units: inches"))
    elif case == "missing_mesh":
        manifest.write_text(manifest.read_text().replace("meshes/box.ply", "meshes/nope.obj"))
    elif case == "unknown_param":
        args = ["--set", "combine.nosuch=1"]
    result = spot("run", folder, *args, env=engine_env, check=False)
    assert result.returncode == 2
    line = error_line(result)
    assert expected in line
    if case not in ("unknown_param",):
        assert str(folder.name) in line or "spot.yaml" in line


def test_bad_capture_reported_without_losing_cache(capture_folder, engine_env):
    spot("run", capture_folder, env=engine_env)
    cache = capture_folder / ".spot-cache"
    before = {
        p: p.stat().st_mtime_ns
        for p in cache.rglob("*")
        if p.is_file() and "index" not in p.parts and p.name != "raw-hashes.json" and "locks" not in p.parts
    }
    (capture_folder / "meshes" / "box.ply").write_bytes(b"garbage")
    result = spot("run", capture_folder, env=engine_env, check=False)
    assert result.returncode == 1
    assert "stage size failed on box" in result.stderr
    for path, mtime in before.items():
        assert path.exists() and path.stat().st_mtime_ns == mtime


def test_debug_shows_traceback(capture_folder, engine_env):
    result = spot("run", capture_folder / "nowhere", "--debug", env=engine_env, check=False)
    assert result.returncode != 0 and "Traceback" in result.stderr


def test_cli_run_status_stages_and_inspect(capture_folder, engine_env, tmp_path):
    result = spot("stages", env=engine_env)
    assert "combine" in result.stdout and "scale=2.0" in result.stdout
    spot("run", capture_folder, env=engine_env)
    status = json.loads(spot("status", capture_folder, "--json", env=engine_env).stdout)
    assert {r["state"] for r in status} == {"cached"}
    status = json.loads(
        spot("status", capture_folder, "--json", "--set", "frames.gain=2", env=engine_env).stdout
    )
    stale = {f"{r['stage']}/{r['subject']}": r["reasons"] for r in status if r["state"] == "stale"}
    assert stale["frames/demo_a"] == ["params.gain"]
    assert stale["combine/demo_a"] == ["upstream.frames", "upstream.size.thing"]
    assert stale["size/thing"] == ["upstream.frames"]
    assert "size/box" not in stale

    out = tmp_path / "all.rrd"
    spot("inspect", capture_folder, "--save", out, env=engine_env)
    rows: dict[str, int] = {}
    for chunk in RrdReader(out).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/demo_a/frames/rgb"] == 5
    assert rows["/demo_a/frames/mean"] == 5
    assert rows["/demo_b/combine/value"] == 4
    assert rows["/thing_scan/frames/rgb"] == 3
    one = tmp_path / "combine.rrd"
    spot("inspect", capture_folder, "--stage", "combine", "--save", one, env=engine_env)
    assert {c.entity_path.split("/")[2] for c in RrdReader(one).stream()} == {"combine"}


def test_sigkill_mid_stage_leaves_no_entry(capture_folder, engine_env):
    cache = capture_folder / ".spot-cache"
    proc = subprocess.Popen(
        [*CLI, "run", str(capture_folder), "--set", "combine.sleep_s=30"],
        env=engine_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 60
    # Wait until the combine stage is running: sizes are done and a staging folder exists.
    while time.time() < deadline:
        if len(entries(cache, "size")) == 2 and list(cache.glob("tmp/*")):
            break
        time.sleep(0.05)
    time.sleep(0.5)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert entries(cache, "frames") and entries(cache, "size")
    assert not entries(cache, "combine")
    spot("run", capture_folder, env=engine_env)
    assert len(entries(cache, "combine")) == 2
    assert not list((cache / "tmp").iterdir())


def test_two_concurrent_runs_make_one_entry_per_key(capture_folder, engine_env):
    cmd = [*CLI, "run", str(capture_folder), "--set", "combine.sleep_s=1"]
    procs = [
        subprocess.Popen(cmd, env=engine_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    results = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), results
    cache = capture_folder / ".spot-cache"
    for stage, count in {"frames": 3, "size": 2, "combine": 2, "total": 1}.items():
        assert len(entries(cache, stage)) == count
    for entry in entries(cache, "combine"):
        record = json.loads((entry / "manifest.json").read_text())
        assert record["outputs"]["combined.json"]
    assert not list((cache / "tmp").iterdir())
    # A third, serial run with a fresh cache produces identical outputs.
    env = dict(engine_env, SPOT_CACHE=str(capture_folder.parent / "other-cache"))
    spot("run", capture_folder, "--set", "combine.sleep_s=1", env=env)
    other = capture_folder.parent / "other-cache"
    for stage in ("frames", "size", "combine", "total"):
        digests = [json.loads((e / "manifest.json").read_text())["outputs"] for e in entries(cache, stage)]
        again = [json.loads((e / "manifest.json").read_text())["outputs"] for e in entries(other, stage)]
        assert digests == again


@pytest.mark.parametrize(
    "args, expected",
    [
        (["synth", "juggling", "--out", "x"], "synth juggling: unknown task"),
        (["synth", "pour-water", "--out", "x", "--format", "polycam"], "--format polycam: expected one of"),
        (["synth", "pour-water", "--out", "x", "--rgb-size", "big"], "--rgb-size big: expected WIDTHxHEIGHT"),
    ],
)
def test_synth_bad_arguments(args, expected, engine_env, tmp_path):
    result = spot(*args, env=engine_env, check=False)
    assert result.returncode == 2
    assert expected in error_line(result)


def test_task_lists_keep_a_ycb_pair_whole():
    from spot_pipeline.cli import _task_list

    assert _task_list("mug-on-coaster, ycb:025_mug,029_plate,pour-water") == (
        "mug-on-coaster",
        "ycb:025_mug,029_plate",
        "pour-water",
    )
