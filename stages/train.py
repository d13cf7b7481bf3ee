"""Train: the object-trajectory diffusion policy and its end-state classifier, on the folder's exported
dataset; runs when the manifest has a `train:` section (its values are this stage's parameters)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from spot_pipeline.policy.fit import fit
from spot_pipeline.policy.train import TrainConfig

NAME = "train"
VERSION = "1"
SCOPE = "dataset"
UPSTREAM = ("export",)
ENABLED_BY = "train"
LIBRARIES = ("spot_pipeline.policy",)
PUBLISH = {"model": "model"}


@dataclass
class Params(TrainConfig):
    """Network sizes, diffusion, optimisation and augmentation (see TrainConfig)."""


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Train on export's dataset; the model folder holds the checkpoint, a report and plots."""
    fit([inputs["export"].file("dataset")], out_dir / "model", params, rec=rec)
