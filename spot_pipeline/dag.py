"""The pipeline's stage list and its resolution into keyed nodes for one capture folder."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from spot_pipeline.cache import cache_key
from spot_pipeline.errors import InputError
from spot_pipeline.hashing import ContentHasher, library_versions
from spot_pipeline.manifest import Manifest
from spot_pipeline.params import build_params
from spot_pipeline.stage import Stage, load_stage

# The pipeline, in dependency order: the one place that lists the stages. A stage that is
# not built yet is absent here rather than a stub (docs/architecture.md draws the full DAG).
PIPELINE: tuple[str, ...] = (
    "stages.ingest",
    "stages.reconstruct",
    "stages.segment",
    "stages.track",
    "stages.canonicalize",
    "stages.keyframe",
    "stages.export",
    "stages.train",
    "stages.evaluate",
)


def load_pipeline(modules: Sequence[str | ModuleType] | None = None) -> list[Stage]:
    """Load and check stage modules; each may only read stages listed before it."""
    stages = [load_stage(m) for m in (PIPELINE if modules is None else modules)]
    seen: dict[str, Stage] = {}
    for stage in stages:
        if stage.name in seen:
            raise TypeError(f"stage {stage.name} is listed twice")
        for up in stage.upstream:
            if up not in seen:
                raise TypeError(f"stage {stage.name} reads {up}, which is not listed before it")
            if seen[up].scope == "dataset" and stage.scope != "dataset":
                raise TypeError(f"stage {stage.name} cannot read the dataset-wide stage {up}")
        seen[stage.name] = stage
    return stages


@dataclass
class Node:
    """One stage run: a stage applied to one subject, with its resolved inputs and key."""

    stage: Stage
    subject: str
    params: Any
    raw: tuple[Path, ...] = ()
    upstream: dict[str, Node | dict[str, Node]] = field(default_factory=dict)
    context: dict[str, Any] = field(default_factory=dict)
    key: str = ""
    payload: dict[str, Any] = field(default_factory=dict)

    @property
    def id(self) -> str:
        """`stage/subject`, unique within a folder."""
        return f"{self.stage.name}/{self.subject}"

    def upstream_nodes(self) -> list[Node]:
        """Every node this one reads."""
        out: list[Node] = []
        for value in self.upstream.values():
            out += list(value.values()) if isinstance(value, dict) else [value]
        return out


def _subjects(stage: Stage, manifest: Manifest) -> list[str]:
    if stage.scope == "capture":
        return [c.id for c in manifest.captures.values() if c.kind in stage.kinds]
    if stage.scope == "object":
        return [o.name for o in manifest.objects.values()]
    return ["dataset"]


def _raw_inputs(stage: Stage, manifest: Manifest, subject: str) -> tuple[Path, ...]:
    if not stage.reads_raw:
        return ()
    if stage.scope == "capture":
        return (manifest.captures[subject].path,)
    if stage.scope == "object":
        spec = next(o for o in manifest.objects.values() if o.name == subject)
        return (spec.mesh,) if spec.mesh else ()
    return ()


def _link(
    stage: Stage, subject: str, up: Stage, nodes: Mapping[str, dict[str, Node]], manifest: Manifest
) -> Node | dict[str, Node] | None:
    """The upstream node(s) that a node reads from stage `up`, by the two scopes."""
    of_up = nodes[up.name]
    if stage.scope == up.scope and stage.scope != "dataset":
        return of_up.get(subject)
    if stage.scope == "object" and up.scope == "capture":
        spec = next(o for o in manifest.objects.values() if o.name == subject)
        return of_up.get(spec.scan) if spec.scan else None
    if up.scope == "dataset":
        return of_up["dataset"]
    return dict(of_up)  # capture reads every object; dataset reads every capture or object


def resolve(
    manifest: Manifest,
    stages: Sequence[Stage],
    hasher: ContentHasher,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    until: str | None = None,
) -> list[Node]:
    """All nodes for the folder in dependency order, each with its params and cache key."""
    by_name = {s.name: s for s in stages}
    layers_for = _override_layers(manifest, overrides or {}, by_name)
    wanted = _ancestors(until, by_name) if until else set(by_name)
    libraries = library_versions()
    nodes: dict[str, dict[str, Node]] = {}
    ordered: list[Node] = []
    for stage in stages:
        if stage.name not in wanted:
            continue
        switched_off = stage.enabled_by is not None and stage.enabled_by not in manifest.sections
        if switched_off or any(up not in nodes for up in stage.upstream):
            continue
        params = build_params(stage.params_type, stage.name, layers_for.get(stage.name, []))
        nodes[stage.name] = {}
        for subject in _subjects(stage, manifest):
            node = Node(stage, subject, params, raw=_raw_inputs(stage, manifest, subject))
            for up_name in stage.upstream:
                linked = _link(stage, subject, by_name[up_name], nodes, manifest)
                if linked:
                    node.upstream[up_name] = linked
            if stage.context is not None:
                node.context = stage.context(manifest, subject)
            node.payload = _payload(node, hasher, libraries)
            node.key = cache_key(node.payload)
            nodes[stage.name][subject] = node
            ordered.append(node)
    return ordered


def _payload(node: Node, hasher: ContentHasher, libraries: dict[str, str]) -> dict[str, Any]:
    upstream = {
        name: {s: n.key for s, n in value.items()} if isinstance(value, dict) else value.key
        for name, value in node.upstream.items()
    }
    return {
        "stage": node.stage.name,
        "version": node.stage.version,
        "source": node.stage.source_hash,
        "subject": node.subject,
        "params": dataclasses.asdict(node.params),
        "upstream": upstream,
        "raw": {p.name: hasher.tree_hash(p) for p in node.raw},
        "context": node.context,
        "libraries": libraries,
    }


def _override_layers(
    manifest: Manifest, cli: Mapping[str, Mapping[str, Any]], by_name: Mapping[str, Stage]
) -> dict[str, list]:
    layers: dict[str, list] = {}
    sections = {name: values for name, values in manifest.sections.items() if name in by_name}
    for source, overrides in (
        (str(manifest.path), manifest.params),
        (str(manifest.path), sections),
        ("--set", cli),
    ):
        for stage_name, values in overrides.items():
            if stage_name not in by_name:
                known = ", ".join(by_name) or "none built yet"
                raise InputError(None, f"{source}: params.{stage_name}: unknown stage (stages: {known})")
            layers.setdefault(stage_name, []).append((source, values))
    return layers


def _ancestors(name: str, by_name: Mapping[str, Stage]) -> set[str]:
    if name not in by_name:
        raise InputError(None, f"--until {name}: unknown stage (stages: {', '.join(by_name)})")
    out, todo = set(), [name]
    while todo:
        current = todo.pop()
        if current not in out:
            out.add(current)
            todo += list(by_name[current].upstream)
    return out
