"""Training curves: one PNG of per-chunk metrics from a `run_resumable` history."""

from __future__ import annotations

import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def plot_history(history: Sequence[Mapping[str, Any]], path, panels: Mapping[str, Sequence[str]], title: str = ""):
    """One PNG of per-chunk curves: a panel per title, a line per metric (per run when metrics are lists)."""
    from matplotlib.figure import Figure

    path = pathlib.Path(path)
    fig = Figure(figsize=(4.2 * len(panels), 3.4))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    x = np.arange(1, len(history) + 1)
    for ax, (panel, keys) in zip(axes, panels.items(), strict=True):
        for key in keys:
            values = [np.atleast_1d(np.asarray(row.get(key), float)) for row in history]
            width = max(v.size for v in values)
            y = np.stack([np.broadcast_to(v, (width,)) for v in values])
            if np.all(np.isnan(y)):
                continue
            for run in range(y.shape[1]):
                ax.plot(x, y[:, run], "o-", markersize=2, label=key if run == 0 else None,
                        color=f"C{keys.index(key)}", alpha=1.0 if y.shape[1] == 1 else 0.6)
            if "loss" in panel and np.nanmin(y) > 0:
                ax.set_yscale("log")  # losses span decades (TD jumps at each target-network copy)
        stages = [row.get("stage") for row in history]
        for i in range(1, len(stages)):
            if stages[i] != stages[i - 1]:
                ax.axvline(i + 0.5, color="grey", linestyle=":", linewidth=1)
        ax.set_title(panel)
        ax.set_xlabel("chunk")
        ax.set_xlim(0.5, len(history) + 0.5)
        if any(ax.get_legend_handles_labels()[1]):
            ax.legend(fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path

