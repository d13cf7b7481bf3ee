"""Dataset-scope stage summing the combined values of every demo."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

NAME = "total"
VERSION = "1"
SCOPE = "dataset"
UPSTREAM = ("combine",)
PUBLISH = {"total.json": "dataset/total.json"}


@dataclass
class Params:
    """Parameters of the total stage (none)."""


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Sum over demos."""
    per_demo = {
        s: sum(json.loads(a.file("combined.json").read_text())["values"])
        for s, a in inputs["combine"].items()
    }
    (out_dir / "total.json").write_text(json.dumps({"per_demo": per_demo, "total": sum(per_demo.values())}))
