"""The cache and runner: what reruns, what does not, and why."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
from conftest import ENGINE_STAGES

from spot_pipeline import runner
from spot_pipeline.errors import InputError


def run(folder: Path, stages=ENGINE_STAGES, **kw) -> dict[str, str]:
    force = kw.pop("force", ())
    plan = runner.make_plan(folder, stages=stages, **kw)
    return {f"{o.stage}/{o.subject}": o.status for o in runner.run_plan(plan, force=force)}


ALL = {
    "frames/demo_a",
    "frames/demo_b",
    "frames/thing_scan",
    "size/box",
    "size/thing",
    "combine/demo_a",
    "combine/demo_b",
    "total/dataset",
}


def computed(statuses: dict[str, str]) -> set[str]:
    return {k for k, v in statuses.items() if v == "computed"}


def test_dag_resolution_links_scopes(capture_folder):
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    assert {n.id for n in plan.nodes} == ALL
    combine = plan.node("combine", "demo_a")
    assert combine.upstream["frames"].id == "frames/demo_a"
    assert set(combine.upstream["size"]) == {"box", "thing"}
    assert plan.node("size", "thing").upstream["frames"].id == "frames/thing_scan"
    assert "frames" not in plan.node("size", "box").upstream  # the mesh is given
    assert plan.node("size", "box").raw == (capture_folder / "meshes" / "box.ply",)
    assert set(plan.node("total", "dataset").upstream["combine"]) == {"demo_a", "demo_b"}


def test_second_run_runs_nothing_and_outputs_are_published(capture_folder):
    assert computed(run(capture_folder)) == ALL
    assert set(run(capture_folder).values()) == {"cached"}
    out = capture_folder / "spot-out"
    combined = json.loads((out / "demo_a" / "combined.json").read_text())
    means = json.loads((out / "demo_a" / "means.json").read_text())
    sizes = json.loads((out / "sizes" / "box.json").read_text())
    assert sizes["size"] == pytest.approx(0.3)
    assert combined["values"] == pytest.approx([2 * m + 0.3 + combined["sizes"]["thing"] for m in means])
    total = json.loads((out / "dataset" / "total.json").read_text())
    assert total["total"] == pytest.approx(sum(total["per_demo"].values()))


def test_changing_one_param_reruns_that_stage_and_descendants(capture_folder):
    run(capture_folder)
    statuses = run(capture_folder, overrides={"combine": {"scale": 3.0}})
    assert computed(statuses) == {"combine/demo_a", "combine/demo_b", "total/dataset"}
    statuses = run(capture_folder, overrides={"size": {"margin": 0.01}})
    assert computed(statuses) == {
        "size/box",
        "size/thing",
        "combine/demo_a",
        "combine/demo_b",
        "total/dataset",
    }


def test_manifest_params_override_and_cli_wins(capture_folder):
    manifest = capture_folder / "spot.yaml"
    manifest.write_text(manifest.read_text() + "params: {combine: {scale: 5}}\n")
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    assert plan.node("combine", "demo_a").params.scale == 5.0
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES, overrides={"combine": {"scale": 7}})
    assert plan.node("combine", "demo_a").params.scale == 7.0


def test_changing_raw_input_reruns_only_that_capture(capture_folder):
    run(capture_folder)
    shutil.copy(
        capture_folder / "demos/demo_a/rgb/000001.png", capture_folder / "demos/demo_a/rgb/000000.png"
    )
    assert computed(run(capture_folder)) == {"frames/demo_a", "combine/demo_a", "total/dataset"}


def test_editing_stage_source_reruns_it(capture_folder, tmp_path, monkeypatch):
    package = tmp_path / "editable_stages"
    shutil.copytree(Path(__file__).parent / "engine_stages", package)
    monkeypatch.syspath_prepend(str(tmp_path))
    stages = [m.replace("engine_stages", "editable_stages") for m in ENGINE_STAGES]
    run(capture_folder, stages=stages)
    source = package / "size.py"
    source.write_text(
        source.read_text().replace("float(extent) + params.margin", "float(extent) + params.margin + 0.0")
    )
    for name in list(sys.modules):
        if name.startswith("editable_stages"):
            del sys.modules[name]
    statuses = run(capture_folder, stages=stages)
    assert computed(statuses) == {
        "size/box",
        "size/thing",
        "combine/demo_a",
        "combine/demo_b",
        "total/dataset",
    }


def test_force_recomputes_stage_and_downstream(capture_folder):
    run(capture_folder)
    assert computed(run(capture_folder, force=("size",))) == {
        "size/box",
        "size/thing",
        "combine/demo_a",
        "combine/demo_b",
        "total/dataset",
    }
    with pytest.raises(InputError, match="--force nosuch"):
        run(capture_folder, force=("nosuch",))


def test_until_stops_early(capture_folder):
    statuses = run(capture_folder, until="size")
    assert set(statuses) == {"frames/demo_a", "frames/demo_b", "frames/thing_scan", "size/box", "size/thing"}


def test_status_explains_what_changed(capture_folder):
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    assert {r.state for r in runner.plan_status(plan)} == {"missing"}
    runner.run_plan(plan)
    assert {r.state for r in runner.plan_status(plan)} == {"cached"}
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES, overrides={"size": {"margin": 0.5}})
    rows = {f"{r.stage}/{r.subject}": r for r in runner.plan_status(plan)}
    assert rows["frames/demo_a"].state == "cached"
    assert rows["size/box"].state == "stale"
    assert rows["size/box"].reasons == ["params.margin"]
    assert rows["combine/demo_a"].reasons == ["upstream.size.box", "upstream.size.thing"]
    assert rows["total/dataset"].reasons == ["upstream.combine.demo_a", "upstream.combine.demo_b"]


def test_manifest_json_records_payload_digests_time_and_memory(capture_folder):
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    runner.run_plan(plan)
    node = plan.node("frames", "demo_a")
    record = plan.cache.read_manifest("frames", node.key)
    assert record["payload"] == json.loads(json.dumps(node.payload))
    assert set(record["payload"]) == {
        "stage",
        "version",
        "source",
        "subject",
        "params",
        "upstream",
        "raw",
        "context",
        "libraries",
    }
    assert set(record["payload"]["libraries"]) == {"numpy", "open3d", "torch", "opencv-python-headless"}
    assert set(record["outputs"]) == {"means.json", "means.npy"}
    assert record["wall_s"] > 0 and record["peak_rss_mb"] > 10
    entry = plan.cache.entry_dir("frames", node.key)
    assert entry == plan.cache.root / "frames" / node.key[:2] / node.key


def test_failing_stage_leaves_no_entry_and_skips_downstream(capture_folder):
    # A corrupt mesh makes the size stage fail for that object only.
    (capture_folder / "meshes" / "box.ply").write_bytes(b"not a mesh")
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    outcomes = {f"{o.stage}/{o.subject}": o for o in runner.run_plan(plan)}
    assert outcomes["size/box"].status == "failed"
    assert outcomes["size/thing"].status == "computed"
    assert outcomes["combine/demo_a"].status == "skipped"
    assert not plan.cache.has("size", plan.node("size", "box").key)
    assert not list((plan.cache.root / "tmp").iterdir())


def test_raw_hash_memo_is_reused(capture_folder):
    plan = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    memo = json.loads((plan.cache.root / "raw-hashes.json").read_text())
    assert any(k.endswith("000000.png") for k in memo)
    # An unchanged file is not reread: a memo entry with a fake hash is trusted.
    key = next(k for k in memo if k.endswith("demo_a/rgb/000000.png"))
    memo[key][2] = "0" * 64
    (plan.cache.root / "raw-hashes.json").write_text(json.dumps(memo))
    replanned = runner.make_plan(capture_folder, stages=ENGINE_STAGES)
    assert replanned.node("frames", "demo_a").key != plan.node("frames", "demo_a").key
    assert replanned.node("frames", "demo_b").key == plan.node("frames", "demo_b").key
