"""Predict benchmark: the wall time of one `predict` (batch 1, all DDIM steps) of a policy of the default
sizes. The weights are random: the time depends on the network's shape, not on what it learnt, so this
needs no training run."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from spot_pipeline.policy.data import Normaliser
from spot_pipeline.policy.flat import PRECISIONS
from spot_pipeline.policy.network import LANGUAGE_DIM, PolicyNetwork
from spot_pipeline.policy.policy import Policy, PolicyConfig


def predict_times_ms(policy: Policy, history: np.ndarray, task: str, repeats: int) -> list[float]:
    """Wall times (ms) of `repeats` predicts from one history (n, 4, 4), after two that build what is
    cached (the flat network, the step films, the traced sampler)."""
    policy.predict(history, task)
    policy.predict(history, task)
    times = []
    for i in range(repeats):
        started = time.perf_counter()
        policy.predict(history, task, seed=i)
        times.append(1000 * (time.perf_counter() - started))
    return times


def _summary(times: list[float]) -> dict:
    p10, median, p90 = np.percentile(times, [10, 50, 90])
    return {
        "median_ms": round(float(median), 2),
        "p10_ms": round(float(p10), 2),
        "p90_ms": round(float(p90), 2),
        "min_ms": round(float(np.min(times)), 2),
    }


def bench_predict(repeats: int = 200, config: PolicyConfig | None = None) -> dict:
    """Median, 10th and 90th percentile and fastest wall time (ms) of one predict in every precision of
    the products (8-bit, the default, half and single), the three timed in turn so that a machine whose
    speed drifts slows all alike."""
    config = config or PolicyConfig()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    normaliser = Normaliser.fit(rng.uniform(-0.3, 0.3, (64, 3)))
    embedding = rng.normal(size=(1, LANGUAGE_DIM)).astype(np.float32)
    network = PolicyNetwork(config.network)
    policies = {
        precision: Policy(
            network, dataclasses.replace(config, precision=precision), normaliser, {"task": "do"}, embedding
        )
        for precision in PRECISIONS
    }
    history = np.repeat(np.eye(4)[None], 2, axis=0)  # (2, 4, 4)
    history[:, :3, 3] = [[0.2, 0.1, 0.05], [0.18, 0.1, 0.08]]
    times: dict[str, list[float]] = {precision: [] for precision in PRECISIONS}
    for _ in range(max(repeats // 10, 1)):
        for precision, policy in policies.items():
            times[precision] += predict_times_ms(policy, history, "task", 10)
    return {
        "benchmark": "predict",
        "repeats": repeats,
        "inference_steps": config.inference_steps,
        "horizon": config.network.horizon,
        "precision": config.precision,
        **_summary(times[config.precision]),  # as configured
        **{f"{precision}_products": _summary(times[precision]) for precision in PRECISIONS},
    }
