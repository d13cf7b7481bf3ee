"""Content-addressed store of stage runs: `<cache>/<stage>/<key[:2]>/<key>/`, atomic, locked."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from spot_pipeline.hashing import ContentHasher, canonical_json, sha256_text

MANIFEST_FILE = "manifest.json"
OUTPUT_DIR = "out"
RECORDING_FILE = "rerun.rrd"


def cache_key(payload: dict[str, Any]) -> str:
    """SHA-256 of the canonical JSON of a key payload."""
    return sha256_text(canonical_json(payload))


def diff_payloads(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the parts of two key payloads that differ, deepest first found."""
    changed = []
    for name in sorted(set(old) | set(new)):
        a, b = old.get(name), new.get(name)
        if a == b:
            continue
        path = f"{prefix}{name}"
        if isinstance(a, dict) and isinstance(b, dict):
            changed += diff_payloads(a, b, path + ".")
        else:
            changed.append(path)
    return changed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Cache:
    """The cache folder: entries, per-key locks, a latest-key index and the raw-hash memo."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).absolute()
        self.root.mkdir(parents=True, exist_ok=True)
        self.hasher = ContentHasher(self.root / "raw-hashes.json")

    def entry_dir(self, stage: str, key: str) -> Path:
        """Where the entry of a stage run lives."""
        return self.root / stage / key[:2] / key

    def has(self, stage: str, key: str) -> bool:
        """True when a complete entry exists (entries only appear complete, by rename)."""
        return (self.entry_dir(stage, key) / MANIFEST_FILE).is_file()

    def read_manifest(self, stage: str, key: str) -> dict[str, Any]:
        """The manifest.json of an entry."""
        return json.loads((self.entry_dir(stage, key) / MANIFEST_FILE).read_text())

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive lock for one key across processes; the kernel drops it if we die."""
        lock_dir = self.root / "locks"
        lock_dir.mkdir(exist_ok=True)
        with open(lock_dir / f"{key}.lock", "a") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def new_staging_dir(self, key: str) -> Path:
        """A fresh private folder to build an entry in before it is renamed into place."""
        staging = self.root / "tmp" / f"{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        (staging / OUTPUT_DIR).mkdir(parents=True)
        return staging

    def commit(self, staging: Path, stage: str, key: str) -> Path:
        """Rename a finished staging folder into place, replacing an older entry (--force)."""
        final = self.entry_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            trash = self.root / "tmp" / f"{key}.old.{uuid.uuid4().hex[:8]}"
            os.rename(final, trash)
            os.rename(staging, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(staging, final)
        return final

    def clean_staging(self) -> None:
        """Remove staging folders left by processes that died (e.g. killed mid-stage)."""
        tmp = self.root / "tmp"
        if not tmp.is_dir():
            return
        for entry in tmp.iterdir():
            parts = entry.name.split(".")
            pid = int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else None
            if pid is None or not _pid_alive(pid):
                shutil.rmtree(entry, ignore_errors=True)

    def _index_file(self, stage: str, folder: Path, subject: str) -> Path:
        name = sha256_text(f"{Path(folder).absolute()}\0{subject}")[:24]
        return self.root / "index" / stage / f"{name}.json"

    def record_latest(self, stage: str, folder: Path, subject: str, key: str) -> None:
        """Remember the latest key of (stage, folder, subject), to explain a later rerun."""
        path = self._index_file(stage, folder, subject)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"folder": str(folder), "subject": subject, "key": key}))
        os.replace(tmp, path)

    def latest(self, stage: str, folder: Path, subject: str) -> str | None:
        """The key most recently computed for (stage, folder, subject), if its entry exists."""
        path = self._index_file(stage, folder, subject)
        try:
            key = json.loads(path.read_text())["key"]
        except (OSError, ValueError, KeyError):
            return None
        return key if self.has(stage, key) else None
