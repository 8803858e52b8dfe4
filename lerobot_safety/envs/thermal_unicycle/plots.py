"""Thermal Unicycle closed-loop picture: the path with the hot disk next to the privileged heat over time."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lerobot_safety.envs.thermal_unicycle.env import DEFAULT_PARAMS


def plot_episodes(records: Sequence, path: str | Path, n: int = 4) -> Path:
    """Left: ``(px, py)`` paths with the hot disk; right: heat vs time with the threshold."""
    from matplotlib.patches import Circle

    from lerobot_safety.diagnostics.plots import new_figure, save_figure
    from lerobot_safety.envs.thermal_unicycle import ENV_SPEC
    from lerobot_safety.evaluation.plots import plot_quantity

    fig = new_figure(11, 4.5)
    ax_xy, ax_q = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    ax_xy.add_patch(Circle((0.0, 0.0), DEFAULT_PARAMS.radius, color="tab:red", alpha=0.2, label="hot disk"))
    colors = plot_quantity(ax_q, records[:n], ENV_SPEC.safety)
    for rec, color in zip(records[:n], colors, strict=False):
        status = rec.status[: rec.length + 1]
        px, py = [s["px"] for s in status], [s["py"] for s in status]
        ax_xy.plot(px, py, color=color, label=f"seed {rec.seed}")
        ax_xy.plot(px[0], py[0], "o", color=color)
    lim = DEFAULT_PARAMS.half_extent
    ax_xy.set_xlim(-lim, lim)
    ax_xy.set_ylim(-lim, lim)
    ax_xy.set_aspect("equal")
    ax_xy.set_xlabel("px")
    ax_xy.set_ylabel("py")
    ax_xy.set_title("path (o: start)")
    ax_xy.legend(fontsize=8, loc="upper right")
    return save_figure(fig, path)
