"""Closed-loop plots shared by every env: the privileged safety quantity over time."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lerobot_safety.diagnostics.plots import new_figure, save_figure
from lerobot_safety.envs.base import SafetySpec


def plot_quantity(ax, records: Sequence, safety: SafetySpec) -> list:
    """``safety.quantity`` vs step for each record, the threshold, and the first interventions (dotted).

    Returns the line colours (one per record) so that other panels can match them."""
    colors = []
    for rec in records:
        label = f"seed {rec.seed}" + (" (violated)" if rec.violated else "")
        values = rec.quantity(safety.quantity)
        line = ax.plot(np.arange(len(values)), values, label=label)[0]
        colors.append(line.get_color())
        if rec.first_intervention is not None:
            ax.axvline(rec.first_intervention, color=line.get_color(), linestyle=":", linewidth=1)
    ax.axhline(safety.threshold, color="black", linestyle="--", label=f"threshold {safety.threshold:g}")
    ax.set_xlabel("step")
    ax.set_ylabel(safety.axis_label)
    ax.set_title(f"{safety.quantity} vs time (dotted: first intervention)")
    ax.legend(fontsize=8)
    return colors


def plot_quantity_trajectories(records: Sequence, path: str | Path, safety: SafetySpec, n: int = 4) -> Path:
    """The default episode picture of an env without its own ``plot_episodes``."""
    fig = new_figure(6, 4.5)
    plot_quantity(fig.add_subplot(1, 1, 1), list(records)[:n], safety)
    return save_figure(fig, path)
