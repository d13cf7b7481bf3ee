"""Demonstrations from the generator's motion plans and a small policy trained on them, shared by the
policy and simulation tests."""

from __future__ import annotations

import numpy as np

from spot_pipeline.policy.data import Demo, Symmetry
from spot_pipeline.policy.network import NetworkConfig
from spot_pipeline.policy.policy import Policy
from spot_pipeline.policy.train import TrainConfig, train
from spot_pipeline.synth.tasks import TASKS, plan_demo, task_objects
from spot_pipeline.trajectory.keyframes import end_state, keyframes

FPS = 15.0
TINY = NetworkConfig(down_dims=(32, 64, 96), step_embed_dim=32, obs_hidden=64, classifier_hidden=64)


def synthetic_demos(task: str, count: int, seed: int) -> list[Demo]:
    """Demos as the export writes them, from the generator's motion plans (the true X_TS): the frames
    from grasp to release, SPOT keyframes, the last keyframe as the end state."""
    spec = TASKS[task]
    source, target = task_objects(spec)
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(count):
        motion = plan_demo(spec, source, target, rng, FPS)
        X_TS = motion.X_TS[motion.grasp_frame : motion.release_frame + 1]
        keys = keyframes(X_TS, FPS)
        is_key = np.zeros(len(X_TS), bool)
        is_key[keys] = True
        stage = np.zeros(len(X_TS), np.int64)
        demos.append(
            Demo(task, spec.description, X_TS, is_key, end_state(len(X_TS), keys, 1), stage, f"d{i}")
        )
    return demos


def train_mug_policy() -> tuple[Policy, list[Demo], list[Demo]]:
    """A tiny mug-on-coaster policy on 7 demos, and the 3 held out."""
    demos = synthetic_demos("mug-on-coaster", 10, seed=4)
    config = TrainConfig(network=TINY, steps=400, batch_size=64, lr=1e-3, warmup_steps=50)
    policy, _ = train(demos[:7], config, {"mug-on-coaster": Symmetry(target_z=True)})
    return policy, demos[:7], demos[7:]
