"""Content hashes: canonical JSON, files and folders (memoised by path, size, mtime), sources."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from importlib import metadata
from pathlib import Path
from typing import Any

# Libraries whose version changes numerical results, so they are part of every cache key.
RESULT_LIBRARIES = ("numpy", "open3d", "torch", "opencv-python-headless")
_BLOCK = 1 << 20


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def canonical_json(value: Any) -> str:
    """Deterministic JSON: sorted keys, no whitespace, dataclasses and paths converted."""
    return json.dumps(_jsonable(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_text(text: str) -> str:
    """SHA-256 hex digest of a UTF-8 string."""
    return hashlib.sha256(text.encode()).hexdigest()


def sha256_file(path: Path) -> str:
    """SHA-256 hex digest of a file's bytes, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            digest.update(block)
    return digest.hexdigest()


def _files_of(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(
        p
        for p in path.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(path).parts)
    )


class ContentHasher:
    """Hashes raw input files and folders, memoised by (path, size, mtime) in a JSON file."""

    def __init__(self, memo_path: Path | None = None) -> None:
        self.memo_path = memo_path
        self._memo: dict[str, list] = {}
        self._dirty = False
        if memo_path is not None and memo_path.is_file():
            try:
                self._memo = json.loads(memo_path.read_text())
            except (OSError, json.JSONDecodeError):
                self._memo = {}  # a damaged memo only costs rehashing

    def file_hash(self, path: Path) -> str:
        """Content hash of one file, from the memo when its size and mtime are unchanged."""
        stat = path.stat()
        key = str(path.resolve())
        known = self._memo.get(key)
        if known and known[0] == stat.st_size and known[1] == stat.st_mtime_ns:
            return known[2]
        digest = sha256_file(path)
        self._memo[key] = [stat.st_size, stat.st_mtime_ns, digest]
        self._dirty = True
        return digest

    def tree_hash(self, path: Path) -> str:
        """Content hash of a file or of a folder (relative paths and file contents)."""
        path = Path(path)
        if path.is_file():
            return self.file_hash(path)
        listing = [[str(p.relative_to(path)), self.file_hash(p)] for p in _files_of(path)]
        return sha256_text(canonical_json(listing))

    def save(self) -> None:
        """Write the memo back atomically (a lost concurrent update only costs rehashing)."""
        if not (self._dirty and self.memo_path):
            return
        self.memo_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.memo_path.with_name(f".{self.memo_path.name}.{os.getpid()}")
        tmp.write_text(json.dumps(self._memo))
        os.replace(tmp, self.memo_path)
        self._dirty = False


def directory_digests(root: Path) -> dict[str, str]:
    """SHA-256 of every file under root, by relative path."""
    return {str(p.relative_to(root)): sha256_file(p) for p in _files_of(root)}


def library_versions() -> dict[str, str]:
    """Installed versions of the libraries that change results."""
    versions = {}
    for name in RESULT_LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions
