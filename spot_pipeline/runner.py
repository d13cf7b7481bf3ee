"""Plan a folder's stage runs, run the missing ones through an executor, publish the outputs."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from rich.console import Console

from spot_pipeline import progress as progress_mod
from spot_pipeline.cache import (
    MANIFEST_FILE,
    OUTPUT_DIR,
    RECORDING_FILE,
    Cache,
    diff_payloads,
)
from spot_pipeline.dag import Node, load_pipeline, resolve
from spot_pipeline.errors import InputError, StageError
from spot_pipeline.executors import Executor, Job, SerialExecutor
from spot_pipeline.hashing import directory_digests
from spot_pipeline.manifest import OUTPUT_DIR as PUBLISH_DIR
from spot_pipeline.manifest import Manifest, load_manifest
from spot_pipeline.stage import Artifact, Inputs
from spot_pipeline.viz import open_recording

CACHE_ENV = "SPOT_CACHE"


def default_cache_dir(folder: Path, override: Path | None = None) -> Path:
    """The cache folder: `--cache`, else $SPOT_CACHE, else FOLDER/.spot-cache."""
    if override is not None:
        return Path(override)
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(folder) / ".spot-cache"


@dataclass
class Plan:
    """Every stage run a folder needs, in dependency order, with its cache."""

    folder: Path
    manifest: Manifest
    cache: Cache
    nodes: list[Node]

    def node(self, stage: str, subject: str) -> Node:
        """Look a node up by stage and subject."""
        return next(n for n in self.nodes if n.stage.name == stage and n.subject == subject)


def make_plan(
    folder: str | Path,
    cache_dir: Path | None = None,
    overrides: dict | None = None,
    until: str | None = None,
    stages: Sequence[str | ModuleType] | None = None,
) -> Plan:
    """Read the manifest, resolve the DAG and compute every key (nothing runs)."""
    folder = Path(folder).absolute()
    manifest = load_manifest(folder)
    cache = Cache(default_cache_dir(folder, cache_dir))
    nodes = resolve(manifest, load_pipeline(stages), cache.hasher, overrides, until)
    cache.hasher.save()
    return Plan(folder, manifest, cache, nodes)


@dataclass
class Outcome:
    """What one node did in a run."""

    stage: str
    subject: str
    key: str
    status: str  # computed, cached, failed, skipped
    wall_s: float = 0.0
    error: BaseException | None = None


@dataclass
class NodeStatus:
    """Whether a node's current key is cached, and if not, why its last result no longer fits."""

    stage: str
    subject: str
    key: str
    state: str  # cached, stale, missing
    reasons: list[str] = field(default_factory=list)


def _artifact(cache: Cache, node: Node) -> Artifact:
    return Artifact(
        node.stage.name,
        node.subject,
        node.key,
        cache.entry_dir(node.stage.name, node.key) / OUTPUT_DIR,
        raw=node.payload.get("raw", {}),
    )


def _inputs(cache: Cache, node: Node) -> Inputs:
    upstream: dict[str, Any] = {}
    for name, value in node.upstream.items():
        if isinstance(value, dict):
            upstream[name] = {s: _artifact(cache, n) for s, n in value.items()}
        else:
            upstream[name] = _artifact(cache, value)
    return Inputs(node.subject, node.raw, upstream, node.context)


class _PeakMemory:
    """Peak resident memory of this process while a stage runs (Linux: reset VmHWM first)."""

    def __enter__(self) -> _PeakMemory:
        # Without this reset (non-Linux), the peak covers the whole process so far.
        with contextlib.suppress(OSError):
            Path("/proc/self/clear_refs").write_text("5")
        return self

    def __exit__(self, *exc: object) -> None:
        self.peak_mb = None
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    self.peak_mb = int(line.split()[1]) / 1024.0
        except OSError:
            import resource

            self.peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def compute_node(cache: Cache, node: Node) -> Path:
    """Run one stage into a staging folder and rename it into the cache (caller holds the lock)."""
    staging = cache.new_staging_dir(node.key)
    try:
        rec = open_recording(staging / RECORDING_FILE, f"{node.subject}/{node.stage.name}")
        start = time.perf_counter()
        with _PeakMemory() as memory:
            try:
                node.stage.run(_inputs(cache, node), node.params, staging / OUTPUT_DIR, rec)
            finally:
                rec.close()
        wall = time.perf_counter() - start
        record = {
            "stage": node.stage.name,
            "subject": node.subject,
            "key": node.key,
            "payload": node.payload,
            "outputs": directory_digests(staging / OUTPUT_DIR),
            "wall_s": round(wall, 4),
            "peak_rss_mb": None if memory.peak_mb is None else round(memory.peak_mb, 1),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "host": socket.gethostname(),
            "pid": os.getpid(),
        }
        (staging / MANIFEST_FILE).write_text(json.dumps(record, indent=2, sort_keys=True))
        return cache.commit(staging, node.stage.name, node.key)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def execute_node(plan: Plan, node: Node, forced: bool) -> str:
    """Bring one node's entry into the cache; return `cached` or `computed`."""
    cache, name = plan.cache, node.stage.name
    status = "cached"
    if forced or not cache.has(name, node.key):
        with cache.lock(node.key):
            # Another process may have finished this key while we waited for the lock.
            if forced or not cache.has(name, node.key):
                compute_node(cache, node)
                status = "computed"
    cache.record_latest(name, plan.folder, node.subject, node.key)
    publish(plan, node)
    return status


def publish(plan: Plan, node: Node) -> None:
    """Copy a node's declared outputs to FOLDER/spot-out/ where people look for them."""
    source_root = plan.cache.entry_dir(node.stage.name, node.key) / OUTPUT_DIR
    for source_name, template in node.stage.publish.items():
        source = source_root / source_name
        if not source.exists():
            continue
        dest = plan.folder / PUBLISH_DIR / template.format(subject=node.subject)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
        if source.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(source, tmp)
            if dest.exists():
                shutil.rmtree(dest)
            os.rename(tmp, dest)
        else:
            shutil.copy2(source, tmp)
            os.replace(tmp, dest)


def forced_nodes(plan: Plan, force: Sequence[str]) -> set[str]:
    """Ids of the nodes of the forced stages and of everything downstream of them."""
    names = {n.stage.name for n in plan.nodes}
    for stage in force:
        if stage not in names:
            raise InputError(None, f"--force {stage}: unknown stage (stages: {', '.join(sorted(names))})")
    out: set[str] = set()
    for node in plan.nodes:  # dependency order, so upstream marks are already known
        if node.stage.name in force or any(u.id in out for u in node.upstream_nodes()):
            out.add(node.id)
    return out


def run_plan(
    plan: Plan,
    executor: Executor | None = None,
    force: Sequence[str] = (),
    console: Console | None = None,
) -> list[Outcome]:
    """Run every node that is not cached (and every forced one), showing progress."""
    executor = executor or SerialExecutor()
    plan.cache.clean_staging()
    forced = forced_nodes(plan, force)
    todo = [n for n in plan.nodes if n.id in forced or not plan.cache.has(n.stage.name, n.key)]
    outcomes: dict[str, Outcome] = {}
    # Cached nodes are published straight away; the executor only sees the missing work.
    for node in plan.nodes:
        if node not in todo:
            execute_node(plan, node, forced=False)
            outcomes[node.id] = Outcome(node.stage.name, node.subject, node.key, "cached")
    if not todo:
        return [outcomes[n.id] for n in plan.nodes]

    with progress_mod.make_progress(console) as display:
        overall = display.add_task("[bold]pipeline", total=len(todo), unit="runs")

        def job_fn(node: Node):
            def fn() -> str:
                label = f"{node.stage.name:<12} {node.subject}"
                row = display.add_task(label, total=None, unit="frames")
                start = time.perf_counter()
                try:
                    with progress_mod.reporting_to(display, row):
                        status = execute_node(plan, node, forced=node.id in forced)
                except InputError:
                    raise
                except Exception as exc:
                    raise StageError(node.stage.name, node.subject, exc) from exc
                finally:
                    display.update(
                        row, total=display.tasks[row].total or 1, completed=display.tasks[row].total or 1
                    )
                    display.advance(overall)
                outcomes[node.id] = Outcome(
                    node.stage.name, node.subject, node.key, status, time.perf_counter() - start
                )
                return status

            return fn

        jobs = [Job(n.id, tuple(u.id for u in n.upstream_nodes() if u in todo), job_fn(n)) for n in todo]
        results = executor.execute(jobs)
    for node in todo:
        result = results[node.id]
        if result.status != "ok":
            outcomes[node.id] = Outcome(
                node.stage.name, node.subject, node.key, result.status, error=result.error
            )
    return [outcomes[n.id] for n in plan.nodes]


def plan_status(plan: Plan) -> list[NodeStatus]:
    """Each node's state in the cache; for a stale node, which parts of its key changed."""
    out = []
    for node in plan.nodes:
        name = node.stage.name
        if plan.cache.has(name, node.key):
            out.append(NodeStatus(name, node.subject, node.key, "cached"))
            continue
        previous = plan.cache.latest(name, plan.folder, node.subject)
        if previous is None:
            out.append(NodeStatus(name, node.subject, node.key, "missing"))
            continue
        old_payload = plan.cache.read_manifest(name, previous)["payload"]
        reasons = diff_payloads(old_payload, node.payload)
        out.append(NodeStatus(name, node.subject, node.key, "stale", reasons))
    return out


def recordings(plan: Plan, stage: str | None = None) -> list[Path]:
    """Rerun recordings of the plan's cached entries (optionally of one stage)."""
    paths = []
    for node in plan.nodes:
        if stage and node.stage.name != stage:
            continue
        path = plan.cache.entry_dir(node.stage.name, node.key) / RECORDING_FILE
        if path.is_file():
            paths.append(path)
    return paths
