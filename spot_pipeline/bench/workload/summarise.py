"""Summarise the decoded statistics of a capture."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NAME = "summarise"
VERSION = "1"
SCOPE = "capture"
UPSTREAM = ("decode",)


@dataclass
class Params:
    """Parameters of the summary workload."""

    quantile: float = 0.5


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Quantile of each statistic over frames."""
    stats = np.load(inputs["decode"].file("stats.npy"))
    summary = np.quantile(stats, params.quantile, axis=0).tolist()
    (out_dir / "summary.json").write_text(json.dumps(summary))
