"""The evaluation's bar chart: success per task, one bar per method and mode, one panel per perturbation."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_results(path: Path, table: list[dict]) -> None:
    """success.png from the evaluation's cells."""
    perturbations = list(dict.fromkeys(r["perturbation"] for r in table))
    tasks = list(dict.fromkeys(r["task"] for r in table))
    series = list(dict.fromkeys((r["method"], r["mode"]) for r in table))
    fig, axes = plt.subplots(
        1, len(perturbations), figsize=(5 + 3 * len(tasks) * len(perturbations) / 2, 4), squeeze=False
    )
    width = 0.8 / max(len(series), 1)
    for ax, p in zip(axes[0], perturbations, strict=True):
        for k, (method, mode) in enumerate(series):
            values = [
                next(
                    (
                        r["success"]
                        for r in table
                        if (r["task"], r["method"], r["mode"], r["perturbation"]) == (t, method, mode, p)
                    ),
                    np.nan,
                )
                for t in tasks
            ]
            ax.bar(
                np.arange(len(tasks)) + (k - (len(series) - 1) / 2) * width,
                100 * np.array(values),
                width,
                label=f"{method} ({mode})",
            )
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=15)
        ax.set_ylim(0, 105)
        ax.set_ylabel("success (%)")
        ax.set_title(f"perturbation: {p}")
        ax.grid(axis="y", alpha=0.3)
    axes[0][-1].legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
