"""The stage contract: what a module in `stages/` declares, and what its `run` receives."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from types import ModuleType
from typing import Any

from spot_pipeline.hashing import sha256_file, sha256_text

# A stage runs once per capture, once per task object, or once over the whole folder.
SCOPES = ("capture", "object", "dataset")
CAPTURE_KINDS = ("demo", "scan")


@dataclass(frozen=True)
class Artifact:
    """The output folder of one cached stage run."""

    stage: str
    subject: str
    key: str
    path: Path
    raw: Mapping[str, str] = field(default_factory=dict)  # content hash of each raw input file or folder

    def file(self, name: str) -> Path:
        """Path of an output file inside the artifact."""
        return self.path / name


@dataclass(frozen=True)
class Inputs:
    """What a stage's `run` reads: its subject, raw files, upstream artifacts and context."""

    subject: str  # capture id, object role, or "dataset"
    raw: tuple[Path, ...] = ()
    # Per upstream stage: one Artifact when it has the same subject, else {subject: Artifact}.
    upstream: Mapping[str, Artifact | Mapping[str, Artifact]] = field(default_factory=dict)
    context: Mapping[str, Any] = field(default_factory=dict)

    def __getitem__(self, stage: str) -> Any:
        return self.upstream[stage]


@dataclass(frozen=True)
class Stage:
    """A stage module, checked and wrapped."""

    module: ModuleType
    name: str
    upstream: tuple[str, ...]
    scope: str
    kinds: tuple[str, ...]
    params_type: type
    version: str
    reads_raw: bool
    publish: Mapping[str, str]
    libraries: tuple[str, ...]
    run: Callable[..., Any]
    context: Callable[..., dict] | None
    enabled_by: str | None = None  # a manifest section that must be present for the stage to run

    @cached_property
    def source_hash(self) -> str:
        """Hash of the stage module's source and of the library modules it declares."""
        files = [Path(inspect.getfile(self.module))]
        for name in self.libraries:
            module = importlib.import_module(name)
            path = Path(inspect.getfile(module))
            files += sorted(path.parent.rglob("*.py")) if path.name == "__init__.py" else [path]
        return sha256_text("".join(sha256_file(f) for f in files))

    def default_params(self) -> Any:
        """The Params dataclass with its defaults."""
        return self.params_type()


def load_stage(module: ModuleType | str) -> Stage:
    """Check a stage module against the contract and wrap it; TypeError names what is missing."""
    if isinstance(module, str):
        module = importlib.import_module(module)
    where = module.__name__
    for attr in ("NAME", "Params", "VERSION", "run"):
        if not hasattr(module, attr):
            raise TypeError(f"stage module {where} does not define {attr}")
    if not dataclasses.is_dataclass(module.Params):
        raise TypeError(f"{where}.Params must be a dataclass")
    scope = getattr(module, "SCOPE", "capture")
    if scope not in SCOPES:
        raise TypeError(f"{where}.SCOPE must be one of {SCOPES}")
    kinds = tuple(getattr(module, "KINDS", ("demo",)))
    if not set(kinds) <= set(CAPTURE_KINDS):
        raise TypeError(f"{where}.KINDS must be drawn from {CAPTURE_KINDS}")
    if list(inspect.signature(module.run).parameters) != ["inputs", "params", "out_dir", "rec"]:
        raise TypeError(f"{where}.run must take (inputs, params, out_dir, rec)")
    return Stage(
        module=module,
        name=module.NAME,
        upstream=tuple(getattr(module, "UPSTREAM", ())),
        scope=scope,
        kinds=kinds,
        params_type=module.Params,
        version=str(module.VERSION),
        reads_raw=bool(getattr(module, "READS_RAW", False)),
        publish=dict(getattr(module, "PUBLISH", {})),
        libraries=tuple(getattr(module, "LIBRARIES", ())),
        run=module.run,
        context=getattr(module, "context", None),
        enabled_by=getattr(module, "ENABLED_BY", None),
    )
