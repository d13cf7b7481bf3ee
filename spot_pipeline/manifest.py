"""The `spot.yaml` manifest of a capture folder: schema, validation and capture discovery."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from spot_pipeline.errors import InputError
from spot_pipeline.formats import detect_format

MANIFEST_NAME = "spot.yaml"
OUTPUT_DIR = "spot-out"
ROLES = ("source", "target")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
# Sections that switch on a stage at the end of the DAG, with that stage's parameters as values.
SECTIONS = ("train", "evaluate")
_TOP_KEYS = {"task", "description", "objects", "demos", "params", *SECTIONS}
_OBJECT_KEYS = {"name", "mesh", "scan", "units", "prompt", "symmetry", "task_symmetry"}
SYMMETRIES = ("z",)  # the object looks the same turned about its own z axis
# Folders that never hold captures: the pipeline's own output and cache, and hidden ones.
_SKIP_DIRS = {OUTPUT_DIR, ".spot-cache", "gt", "meshes", "__pycache__"}


@dataclass(frozen=True)
class Capture:
    """One RGB-D capture in the folder: a demonstration or an object scan."""

    id: str  # the capture's file or folder name, unique within the folder
    path: Path
    format: str
    kind: str  # "demo" or "scan"


@dataclass(frozen=True)
class ObjectSpec:
    """A task object: its mesh is given as a file or reconstructed from a scan capture."""

    role: str
    name: str
    mesh: Path | None = None
    scan: str | None = None  # id of the scan capture
    units: str = "m"
    prompt: dict[str, list[float]] | None = None
    symmetry: str | None = None  # "z": a solid of revolution about the object frame's z axis
    # "z": the task is the same for any turn of the object about its z axis, though the object need not
    # look the same (the mug a kettle pours into: its handle does not matter). Only the policy uses it.
    task_symmetry: str | None = None


@dataclass(frozen=True)
class Manifest:
    """A validated manifest with its captures resolved to paths."""

    folder: Path
    path: Path
    task: str
    description: str
    objects: dict[str, ObjectSpec]
    captures: dict[str, Capture]
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    sections: dict[str, dict[str, Any]] = field(default_factory=dict)  # train:, evaluate:

    @property
    def demos(self) -> list[Capture]:
        """The demonstration captures, in name order."""
        return [c for c in self.captures.values() if c.kind == "demo"]

    @property
    def scans(self) -> list[Capture]:
        """The object scan captures, in name order."""
        return [c for c in self.captures.values() if c.kind == "scan"]


def find_captures(folder: Path, max_depth: int = 2) -> list[Path]:
    """Every capture under folder (not descending into captures), sorted by path."""
    found: list[Path] = []

    def visit(directory: Path, depth: int) -> None:
        for entry in sorted(directory.iterdir()):
            if entry.name.startswith(".") or entry.name in _SKIP_DIRS:
                continue
            if detect_format(entry) is not None:
                found.append(entry)
            elif entry.is_dir() and depth < max_depth:
                visit(entry, depth + 1)

    visit(folder, 1)
    return found


def load_manifest(folder: str | Path) -> Manifest:
    """Read and validate FOLDER/spot.yaml; raise InputError naming the file and the key."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "folder does not exist")
    if not folder.is_dir():
        raise InputError(folder, "is not a folder")
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise InputError(path, f"no {MANIFEST_NAME} manifest in this folder")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(path, f"not valid YAML{where}") from None
    return parse_manifest(raw, folder, path)


def parse_manifest(raw: Any, folder: Path, path: Path) -> Manifest:
    """Validate the parsed YAML of a manifest."""

    def fail(key: str, problem: str) -> InputError:
        return InputError(path, f"{key}: {problem}")

    if not isinstance(raw, dict):
        raise InputError(path, "must be a mapping with keys task, description, objects")
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise fail(unknown[0], f"unknown key (expected one of {', '.join(sorted(_TOP_KEYS))})")
    task = raw.get("task")
    if not isinstance(task, str) or not task.strip():
        raise fail("task", "required, a non-empty string")
    description = raw.get("description", task)
    if not isinstance(description, str):
        raise fail("description", "must be a string")

    objects_raw = raw.get("objects")
    if not isinstance(objects_raw, dict):
        raise fail("objects", "required, a mapping with 'source' and 'target'")
    for role in objects_raw:
        if role not in ROLES:
            raise fail(f"objects.{role}", "unknown role (expected source or target)")
    on_disk: dict[str, Path] = {}
    for capture_path in find_captures(folder):
        if on_disk.setdefault(capture_path.name, capture_path) != capture_path:
            raise InputError(capture_path, "another capture has the same name; names must be unique")
    objects = {}
    for role in ROLES:
        if role not in objects_raw:
            raise fail(f"objects.{role}", "required")
        objects[role] = _parse_object(role, objects_raw[role], folder, on_disk, fail)
    names = [o.name for o in objects.values()]
    if len(set(names)) != len(names):
        raise fail("objects", "source and target need different names")

    scan_ids = {o.scan for o in objects.values() if o.scan}
    captures = {
        cid: Capture(cid, on_disk[cid], detect_format(on_disk[cid]), "scan") for cid in sorted(scan_ids)
    }
    for capture_path in _resolve_demos(raw.get("demos"), folder, on_disk, fail):
        if capture_path.name in scan_ids:
            continue
        captures.setdefault(
            capture_path.name, Capture(capture_path.name, capture_path, detect_format(capture_path), "demo")
        )
    captures = dict(sorted(captures.items()))

    params = raw.get("params") or {}
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        raise fail("params", "must map stage names to mappings of parameter values")
    sections = {}
    for name in SECTIONS:
        if name in raw:
            value = raw[name]
            if value is True or value is None:
                value = {}
            if not isinstance(value, dict):
                raise fail(name, "must be a mapping of parameter values (or `true` for the defaults)")
            sections[name] = value
    return Manifest(folder, path, task, description, objects, captures, params, sections)


def _parse_object(role, spec, folder: Path, on_disk: dict[str, Path], fail) -> ObjectSpec:
    key = f"objects.{role}"
    if not isinstance(spec, dict):
        raise fail(key, "must be a mapping with name and mesh or scan")
    unknown = sorted(set(spec) - _OBJECT_KEYS)
    if unknown:
        raise fail(f"{key}.{unknown[0]}", "unknown key")
    name = spec.get("name")
    if not isinstance(name, str) or not name.strip() or "/" in name:
        raise fail(f"{key}.name", "required, a name without '/'")
    if ("mesh" in spec) == ("scan" in spec):
        raise fail(key, "give exactly one of mesh or scan")
    units = spec.get("units", "m")
    if units not in UNITS:
        raise fail(f"{key}.units", f"must be one of {', '.join(UNITS)}")
    mesh = scan = None
    if "mesh" in spec:
        mesh = folder / str(spec["mesh"])
        if mesh.suffix.lower() not in MESH_SUFFIXES:
            raise fail(f"{key}.mesh", f"unsupported mesh type {mesh.suffix!r}")
        if not mesh.is_file():
            raise fail(f"{key}.mesh", f"file {spec['mesh']} not found")
    else:
        scan_path = folder / str(spec["scan"])
        if not scan_path.exists():
            raise fail(f"{key}.scan", f"{spec['scan']} not found")
        if detect_format(scan_path) is None:
            raise fail(f"{key}.scan", f"{spec['scan']} is not a capture of a known format")
        if on_disk.get(scan_path.name) != scan_path:
            raise fail(f"{key}.scan", f"{spec['scan']} must lie within two levels of the folder")
        scan = scan_path.name
    prompt = spec.get("prompt")
    if prompt is not None:
        prompt = _parse_prompt(prompt, f"{key}.prompt", fail)
    symmetries = {}
    for kind in ("symmetry", "task_symmetry"):
        value = spec.get(kind)
        if value in ("none", False):
            value = None
        if value is not None and value not in SYMMETRIES:
            raise fail(f"{key}.{kind}", f"must be one of {', '.join(SYMMETRIES)} or none")
        symmetries[kind] = value
    return ObjectSpec(role, name, mesh, scan, units, prompt, **symmetries)


def _parse_prompt(prompt, key: str, fail) -> dict[str, list[float]]:
    if not isinstance(prompt, dict) or len(prompt) != 1 or next(iter(prompt)) not in ("box", "point"):
        raise fail(key, "must be {box: [x0, y0, x1, y1]} or {point: [u, v]}")
    kind, values = next(iter(prompt.items()))
    size = 4 if kind == "box" else 2
    if not (
        isinstance(values, list) and len(values) == size and all(isinstance(v, (int, float)) for v in values)
    ):
        raise fail(f"{key}.{kind}", f"must be a list of {size} numbers")
    if kind == "box" and not (values[0] < values[2] and values[1] < values[3]):
        raise fail(f"{key}.box", "must satisfy x0 < x1 and y0 < y1")
    return {kind: [float(v) for v in values]}


def _resolve_demos(globs, folder: Path, on_disk: dict[str, Path], fail) -> list[Path]:
    if globs is None:
        return list(on_disk.values())
    if isinstance(globs, str):
        globs = [globs]
    if not isinstance(globs, list) or not all(isinstance(g, str) for g in globs):
        raise fail("demos", "must be a list of glob patterns")
    matched: list[Path] = []
    for pattern in globs:
        hits = [p for p in sorted(folder.glob(pattern)) if detect_format(p) is not None]
        if not hits:
            raise fail("demos", f"pattern {pattern!r} matches no capture")
        matched += [p for p in hits if p not in matched]
    for p in matched:
        if on_disk.get(p.name) != p:
            raise fail("demos", f"{p.relative_to(folder)} must lie within two levels of the folder")
    return matched
