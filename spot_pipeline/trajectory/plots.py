"""Plots of trajectories in the target frame (PNG, matplotlib without a display)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from spot_pipeline.trajectory.canonical import tilt
from spot_pipeline.trajectory.filters import speeds


def plot_episode(
    path: Path, timestamps: np.ndarray, X_TS: np.ndarray, is_key: np.ndarray, stage: np.ndarray, fps: float
) -> None:
    """One episode: the path in the target frame (top and side views) with keyframes, tilt and speeds."""
    t = np.asarray(timestamps) - timestamps[0]
    p = X_TS[:, :3, 3] * 100  # cm
    inside = np.asarray(stage) >= 0
    linear, angular = speeds(X_TS, fps)
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for ax, (a, b, label) in zip(axes[0], ((0, 1, "top view: x–y"), (0, 2, "side view: x–z")), strict=True):
        ax.plot(p[:, a], p[:, b], color="0.75", lw=1, label="whole video")
        held = np.where(inside[:, None], p, np.nan)
        ax.plot(held[:, a], held[:, b], lw=2, label="manipulation")
        ax.scatter(p[is_key, a], p[is_key, b], color="crimson", zorder=3, s=25, label="keyframes")
        ax.scatter([0], [0], marker="+", color="k", s=80, label="target origin")
        ax.set(title=f"source in target, {label}", xlabel="cm", ylabel="cm", aspect="equal")
        ax.legend(fontsize=8)
    axes[1, 0].plot(t, np.degrees(tilt(X_TS)))
    axes[1, 0].set(title="tilt of the source (°)", xlabel="s")
    axes[1, 1].plot(t, linear * 100, label="translation (cm/s)")
    axes[1, 1].plot(t, np.degrees(angular), label="rotation (°/s)")
    axes[1, 1].set(title="speed in the target frame", xlabel="s")
    axes[1, 1].legend(fontsize=8)
    for ax in axes[1]:
        for k in np.nonzero(is_key)[0]:
            ax.axvline(t[k], color="crimson", lw=0.5, alpha=0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_dataset(path: Path, episodes: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
    """All episodes (name, X_TS (N, 4, 4), is_key (N,)) overlaid in the target frame, with tilt."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    for name, X_TS, is_key in episodes:
        p = X_TS[:, :3, 3] * 100
        (line,) = axes[0].plot(p[:, 0], p[:, 1], lw=1, label=name)
        axes[1].plot(p[:, 0], p[:, 2], lw=1, color=line.get_color())
        axes[0].scatter(p[is_key, 0], p[is_key, 1], s=8, color=line.get_color())
        axes[1].scatter(p[is_key, 0], p[is_key, 2], s=8, color=line.get_color())
        axes[2].plot(np.linspace(0, 1, len(X_TS)), np.degrees(tilt(X_TS)), lw=1, color=line.get_color())
    axes[0].set(title="top view (cm)", aspect="equal")
    axes[1].set(title="side view (cm)", aspect="equal")
    axes[2].set(title="tilt (°) over the manipulation", xlabel="share of the episode")
    if len(episodes) <= 12:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
