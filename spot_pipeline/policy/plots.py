"""Plots of training: loss curves, and sampled rollouts over the demos in the target frame."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from spot_pipeline.policy.data import Demo
from spot_pipeline.policy.policy import Rollout


def _smooth(values: list[float], window: int = 25) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    if len(v) < window:
        return v
    return np.convolve(v, np.ones(window) / window, mode="valid")


def plot_losses(path: Path, history: dict[str, list[float]]) -> None:
    """Diffusion and end-state losses (raw and smoothed) and the learning rate over the steps."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, key in zip(axes[:2], ("diffusion_loss", "end_loss"), strict=True):
        ax.plot(history["step"], history[key], lw=0.5, alpha=0.4)
        smooth = _smooth(history[key])
        ax.plot(np.arange(len(smooth)) + (len(history[key]) - len(smooth)), smooth, lw=1.5)
        ax.set(title=key.replace("_", " "), xlabel="step", yscale="log")
    axes[2].plot(history["step"], history["lr"])
    axes[2].set(title="learning rate", xlabel="step")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_rollouts(path: Path, demos: list[Demo], rollouts: list[tuple[str, Rollout]]) -> None:
    """The demos (grey) and sampled rollouts (coloured, keyframes marked) in the target frame, top and
    side views, and the end-state probability along each rollout."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    for demo in demos:
        p = demo.X_TS[:, :3, 3] * 100
        axes[0].plot(p[:, 0], p[:, 1], color="0.75", lw=1)
        axes[1].plot(p[:, 0], p[:, 2], color="0.75", lw=1)
    for label, rollout in rollouts:
        p = rollout.X_TS[:, :3, 3] * 100
        (line,) = axes[0].plot(p[:, 0], p[:, 1], "-o", ms=3, lw=1.2, label=label)
        axes[1].plot(p[:, 0], p[:, 2], "-o", ms=3, lw=1.2, color=line.get_color())
        axes[2].plot(rollout.end_probability, "-o", ms=3, color=line.get_color())
    axes[0].set(title="top view (cm): demos grey, rollouts coloured", aspect="equal")
    axes[1].set(title="side view (cm)", aspect="equal")
    axes[2].axhline(0.95, color="k", ls="--", lw=0.8)
    axes[2].set(
        title="end-state probability along each rollout", xlabel="executed keyframe", ylim=(-0.02, 1.02)
    )
    if len(rollouts) <= 12:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
