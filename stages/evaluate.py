"""Evaluate: the trained policy in closed loop on a simulated Franka Panda; runs when the manifest has an
`evaluate:` section (its values are this stage's parameters)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

NAME = "evaluate"
VERSION = "1"
SCOPE = "dataset"
UPSTREAM = ("export", "train")
ENABLED_BY = "evaluate"
LIBRARIES = ("spot_pipeline.sim", "spot_pipeline.policy", "spot_pipeline.tracking")
PUBLISH = {"eval": "eval"}


@dataclass
class Params:
    """Episodes, modes, perturbations, baselines and the success tolerances."""

    episodes: int = 10
    seed: int = 0
    modes: list[str] = field(default_factory=lambda: ["oracle", "perception"])
    perturbations: list[str] = field(default_factory=lambda: ["none", "slip"])
    replay: bool = True  # the open-loop replay baseline
    noise_m: float = 0.002  # oracle pose noise
    noise_deg: float = 1.0
    camera_hz: float = 7.5
    max_steps: int = 25
    record: bool = True  # a Rerun recording per episode under eval/episodes/
    check: str = ""  # place | pour (default: from the demos' tilt)
    tolerance_m: float = 0.02
    tilt_deg: float = 10.0
    weld: bool = False  # debugging only: weld the source to the hand instead of holding it by friction


def config_of(params: Params):
    """The library's EvaluateConfig from the stage parameters (imported here: PyBullet and torch load
    only when the stage runs)."""
    from spot_pipeline.sim.checks import CheckConfig
    from spot_pipeline.sim.evaluate import EvaluateConfig

    return EvaluateConfig(
        episodes=params.episodes,
        seed=params.seed,
        modes=tuple(params.modes),
        perturbations=tuple(params.perturbations),
        replay=params.replay,
        noise_m=params.noise_m,
        noise_deg=params.noise_deg,
        camera_hz=params.camera_hz,
        max_steps=params.max_steps,
        record=params.record,
        weld=params.weld,
        check=CheckConfig(kind=params.check, tolerance_m=params.tolerance_m, tilt_deg=params.tilt_deg),
    )


def run(inputs, params: Params, out_dir: Path, rec) -> None:
    """Evaluate train's model on the scenes of export's dataset."""
    from spot_pipeline import viz
    from spot_pipeline.sim.evaluate import evaluate

    report = evaluate(
        inputs["train"].file("model"),
        out_dir / "eval",
        config_of(params),
        datasets=[inputs["export"].file("dataset")],
    )
    for row in report["cells"]:
        name = f"{row['task']}/{row['method']}-{row['mode']}-{row['perturbation']}"
        text = f"success {100 * row['success']:.0f}% over {row['episodes']} episodes"
        viz.log_text(rec, f"results/{name}", text)
