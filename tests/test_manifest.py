"""Manifest validation and parameter overrides: each mistake named by file and key."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from spot_pipeline.errors import InputError
from spot_pipeline.manifest import find_captures, load_manifest
from spot_pipeline.params import build_params, parse_set_options


def test_manifest_resolves_demos_scans_and_objects(capture_folder):
    m = load_manifest(capture_folder)
    assert m.task == "test-task"
    assert [c.id for c in m.demos] == ["demo_a", "demo_b"]
    assert [c.id for c in m.scans] == ["thing_scan"]
    assert m.objects["source"].mesh == capture_folder / "meshes" / "box.ply"
    assert m.objects["target"].scan == "thing_scan"
    assert all(c.format == "folder" for c in m.captures.values())


def test_demo_globs_select_captures(capture_folder):
    text = (capture_folder / "spot.yaml").read_text()
    (capture_folder / "spot.yaml").write_text(text + "demos: [demos/demo_b]\n")
    assert [c.id for c in load_manifest(capture_folder).demos] == ["demo_b"]
    (capture_folder / "spot.yaml").write_text(text + "demos: [demos/zzz*]\n")
    with pytest.raises(InputError, match="demos: pattern 'demos/zzz\\*' matches no capture"):
        load_manifest(capture_folder)


@pytest.mark.parametrize(
    "edit, message",
    [
        (("task: test-task", "task: ''"), "task: required"),
        (("objects:", "things: 1\nobjects:"), "things: unknown key"),
        (("source: {name: box,", "source: {name: box, colour: red,"), "objects.source.colour: unknown key"),
        (
            ("target: {name: thing, scan: scans/thing_scan}", "target: {name: box, scan: scans/thing_scan}"),
            "objects: source and target need different names",
        ),
        (("scans/thing_scan}", "scans/missing}"), "objects.target.scan: scans/missing not found"),
        (("units: m}", "units: m, prompt: {box: [5, 5, 1, 1]}}"), "objects.source.prompt.box: must satisfy"),
        (
            ("units: m}", "units: m, prompt: {point: [1]}}"),
            "objects.source.prompt.point: must be a list of 2",
        ),
        (("meshes/box.ply", "meshes/box.xyz"), "objects.source.mesh: unsupported mesh type"),
        (("units: m}", "units: m, symmetry: y}"), "objects.source.symmetry: must be one of z or none"),
        (("objects:", "train: 3\nobjects:"), "train: must be a mapping"),
    ],
)
def test_manifest_errors_name_the_key(capture_folder, edit, message):
    path = capture_folder / "spot.yaml"
    path.write_text(path.read_text().replace(*edit))
    with pytest.raises(InputError) as info:
        load_manifest(capture_folder)
    assert message in str(info.value)
    assert str(info.value).startswith(str(path))


def test_symmetry_and_a_train_section(capture_folder):
    path = capture_folder / "spot.yaml"
    text = path.read_text().replace("scans/thing_scan}", "scans/thing_scan, symmetry: z}")
    path.write_text(text)
    m = load_manifest(capture_folder)
    assert m.objects["target"].symmetry == "z" and m.objects["source"].symmetry is None
    assert m.objects["target"].task_symmetry is None
    assert m.sections == {}
    turned = text.replace("symmetry: z}", "symmetry: z, task_symmetry: z}")
    path.write_text(turned)
    assert load_manifest(capture_folder).objects["target"].task_symmetry == "z"
    path.write_text(turned.replace("task_symmetry: z", "task_symmetry: x"))
    with pytest.raises(InputError, match="task_symmetry: must be one of z or none"):
        load_manifest(capture_folder)
    path.write_text(text + "train: true\n")
    assert load_manifest(capture_folder).sections == {"train": {}}
    path.write_text(text + "train: {steps: 50}\n")
    assert load_manifest(capture_folder).sections == {"train": {"steps": 50}}


def test_capture_discovery_skips_outputs_and_hidden(capture_folder):
    (capture_folder / "spot-out" / "x" / "rgb").mkdir(parents=True)
    (capture_folder / "spot-out" / "x" / "intrinsics.json").write_text("{}")
    names = [p.name for p in find_captures(capture_folder)]
    assert names == ["demo_a", "demo_b", "thing_scan"]


@dataclass
class _Params:
    iters: int = 3
    step: float = 0.5
    name: str = "a"
    flag: bool = False
    sizes: tuple[int, ...] = (1, 2)
    limit: float | None = None


def test_param_overrides_are_typed():
    layers = [
        ("spot.yaml", {"iters": 5, "step": 1}),
        ("--set", parse_set_options(["t.flag=true", "t.sizes=[3, 4]", "t.limit=0.25", "t.name=b"])["t"]),
    ]
    p = build_params(_Params, "t", layers)
    assert (p.iters, p.step, p.flag, p.sizes, p.limit, p.name) == (5, 1.0, True, (3, 4), 0.25, "b")
    assert isinstance(p.step, float)


@pytest.mark.parametrize(
    "values, message",
    [
        ({"iters": "many"}, "--set: t.iters: expected int"),
        ({"iters": 1.5}, "expected int"),
        ({"flag": 2}, "expected bool"),
        ({"nope": 1}, "t.nope: unknown parameter"),
        ({"sizes": 3}, "expected a list"),
    ],
)
def test_bad_param_values_are_named(values, message):
    with pytest.raises(InputError, match=message):
        build_params(_Params, "t", [("--set", values)])


def test_set_option_syntax():
    with pytest.raises(InputError, match=r"expected STAGE\.PARAM=VALUE"):
        parse_set_options(["noequals"])
