"""Diagnostic plots (PNG files) for safe latent world models.

Every function draws on a fresh :class:`matplotlib.figure.Figure` attached to the Agg canvas
(no pyplot, no global backend switch, no display needed), saves it as a PNG at ``path`` (parent
folders are created) and returns the path.

Label convention: ``1`` / ``True`` = unsafe (drawn red), ``0`` / ``False`` = safe (drawn green).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lerobot_safety.diagnostics.stats import _as_binary, to_numpy, wilson_interval

__all__ = [
    "plot_failure_probability_histogram",
    "plot_frame_strips",
    "plot_intervention_histogram",
    "plot_rate_bars",
]

SAFE_COLOR = "tab:green"
UNSAFE_COLOR = "tab:red"
THRESHOLD_COLOR = "black"


def new_figure(width: float, height: float) -> Figure:
    """A matplotlib figure on the Agg canvas (no display, no global pyplot state)."""
    fig = Figure(figsize=(width, height), constrained_layout=True)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=100)
    return out


def _finite_1d(values: Any) -> np.ndarray:
    arr = to_numpy(values).astype(np.float64).reshape(-1)
    return arr[np.isfinite(arr)]


def _shared_bins(arrays: list[np.ndarray], bins: int, value_range: tuple[float, float] | None) -> np.ndarray:
    """Common bin edges for overlaid histograms (``[0, 1]`` if there is no data at all)."""
    if value_range is None:
        data = np.concatenate(arrays) if arrays else np.empty(0)
        if data.size == 0:
            value_range = (0.0, 1.0)
        else:
            lo, hi = float(data.min()), float(data.max())
            value_range = (lo - 0.5, hi + 0.5) if lo == hi else (lo, hi)
    return np.linspace(value_range[0], value_range[1], bins + 1)


def _threshold_line(ax: Any, threshold: float | None, label: str) -> None:
    if threshold is not None:
        ax.axvline(float(threshold), color=THRESHOLD_COLOR, linestyle="--", linewidth=1.5, label=label)


def plot_intervention_histogram(
    values_by_method: Mapping[str, Any],
    path: str | Path,
    quantity: str = "heat",
    threshold: float | None = None,
    *,
    bins: int = 30,
    title: str | None = None,
) -> Path:
    """Stepped, overlaid histograms of a privileged safety quantity at the moment of intervention.

    Args:
        values_by_method: method name -> values of the true safety quantity (e.g. heat ``h``) at the
            steps where that method's safety filter intervened. Empty arrays are allowed.
        path: output PNG.
        quantity: name of the quantity (x-axis label).
        threshold: optional failure threshold drawn as a vertical dashed line.
        bins: number of shared bins.
        title: figure title (default derived from ``quantity``).
    """
    series = {name: _finite_1d(v) for name, v in values_by_method.items()}
    edges = _shared_bins(list(series.values()), bins, None)
    fig = new_figure(7.0, 4.5)
    ax = fig.add_subplot()
    for name, vals in series.items():
        ax.hist(vals, bins=edges, histtype="step", linewidth=2.0, label=f"{name} (n={vals.size})")
    _threshold_line(ax, threshold, f"threshold = {threshold:g}" if threshold is not None else "")
    if not any(v.size for v in series.values()):
        ax.text(0.5, 0.5, "no interventions", transform=ax.transAxes, ha="center", va="center")
    ax.set_xlabel(quantity)
    ax.set_ylabel("number of interventions")
    ax.set_title(title or f"True {quantity} at the moment of intervention")
    if series or threshold is not None:
        ax.legend()
    return save_figure(fig, path)


def plot_failure_probability_histogram(
    probs: Any,
    path: str | Path,
    eps: float | None = None,
    labels: Any | None = None,
    *,
    label_names: tuple[str, str] = ("label = False", "label = True"),
    bins: int = 25,
    title: str = "Predicted failure probabilities",
) -> Path:
    """Histogram of predicted failure probabilities on ``[0, 1]``.

    Args:
        probs: predicted failure probabilities (e.g. ``max_k p_fail`` of calibration chunks).
        path: output PNG.
        eps: optional shield threshold drawn as a vertical dashed line (chunks left of it are
            accepted).
        labels: optional booleans of the same length as ``probs``; the histogram is then split into
            the ``False`` group (green) and the ``True`` group (red).
        label_names: legend names of the ``False`` and ``True`` groups.
        bins: number of bins on ``[0, 1]``.
        title: figure title.
    """
    p = to_numpy(probs).astype(np.float64).reshape(-1)
    edges = np.linspace(0.0, 1.0, bins + 1)
    fig = new_figure(7.0, 4.5)
    ax = fig.add_subplot()
    if labels is None:
        ax.hist(p, bins=edges, color="tab:blue", alpha=0.8, label=f"all (n={p.size})")
    else:
        mask = _as_binary(labels, "labels")
        if mask.size != p.size:
            raise ValueError(f"labels must have the same length as probs; got {mask.size} and {p.size}")
        for sel, name, color in ((~mask, label_names[0], SAFE_COLOR), (mask, label_names[1], UNSAFE_COLOR)):
            ax.hist(p[sel], bins=edges, color=color, alpha=0.55, label=f"{name} (n={int(sel.sum())})")
    _threshold_line(ax, eps, f"eps = {eps:.3g}" if eps is not None else "")
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("predicted failure probability")
    ax.set_ylabel("count")
    ax.set_title(title)
    ax.legend()
    return save_figure(fig, path)


def plot_rate_bars(
    rates: Mapping[str, tuple[int, int]],
    path: str | Path,
    title: str,
    *,
    ylabel: str = "rate",
    confidence: float = 0.95,
    continuity_correction: bool = True,
) -> Path:
    """Bar chart of rates ``successes / n`` with Wilson score error bars.

    Args:
        rates: bar name -> ``(successes, n)``.
        path: output PNG.
        title: figure title.
        ylabel: y-axis label.
        confidence: confidence level of the intervals (:func:`wilson_interval`).
        continuity_correction: passed to :func:`wilson_interval`.
    """
    names = list(rates)
    fig = new_figure(max(4.0, 1.2 * len(names) + 2.0), 4.5)
    ax = fig.add_subplot()
    if names:
        counts = [(int(s), int(n)) for s, n in (rates[k] for k in names)]
        intervals = [wilson_interval(s, n, confidence, continuity_correction) for s, n in counts]
        values = np.array([s / n for s, n in counts])
        err = np.array([[v - lo for v, (lo, _) in zip(values, intervals)],
                        [hi - v for v, (_, hi) in zip(values, intervals)]])
        xs = np.arange(len(names))
        ax.bar(xs, values, color="tab:blue", alpha=0.8,
               label=f"rate with {100 * confidence:g}% Wilson interval"
               + (" (continuity-corrected)" if continuity_correction else ""))
        ax.errorbar(xs, values, yerr=err, fmt="none", ecolor="black", capsize=6, linewidth=1.5)
        ax.set_xticks(xs, [f"{name}\n{s}/{n}" for name, (s, n) in zip(names, counts)])
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    else:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center")
    ax.set_ylim(0.0, 1.05)
    ax.set_xlabel("condition")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    return save_figure(fig, path)


def _frames(frames: Any, name: str) -> np.ndarray:
    arr = to_numpy(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [T, H, W, 3]; got {tuple(arr.shape)}")
    if arr.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 images; got dtype {arr.dtype}")
    return arr


def plot_frame_strips(
    real_frames: Any,
    imagined_frames: Any,
    true_labels: Any,
    pred_labels: Any,
    path: str | Path,
    title: str,
) -> Path:
    """Two rows of frames: real (top, titled with the true label) and imagined (bottom, titled with
    the predicted label); titles are green for safe and red for unsafe.

    Args:
        real_frames: ``[T, H, W, 3]`` uint8 observed frames.
        imagined_frames: ``[T, H, W, 3]`` uint8 frames decoded from the world model's rollout.
        true_labels: ``[T]`` true unsafe flags (1 = unsafe).
        pred_labels: ``[T]`` predicted unsafe flags (1 = unsafe).
        path: output PNG.
        title: figure title.
    """
    real = _frames(real_frames, "real_frames")
    imagined = _frames(imagined_frames, "imagined_frames")
    true = _as_binary(true_labels, "true_labels")
    pred = _as_binary(pred_labels, "pred_labels")
    steps = real.shape[0]
    if imagined.shape[0] != steps or true.size != steps or pred.size != steps:
        raise ValueError(
            "real_frames, imagined_frames, true_labels and pred_labels must have the same length T; "
            f"got {real.shape[0]}, {imagined.shape[0]}, {true.size}, {pred.size}"
        )
    if steps == 0:
        raise ValueError("plot_frame_strips needs at least one frame")
    fig = new_figure(1.6 * steps + 1.0, 3.8)
    axes = fig.subplots(2, steps, squeeze=False)
    for row, (frames, flags, kind) in enumerate(((real, true, "true"), (imagined, pred, "pred"))):
        for t in range(steps):
            ax = axes[row, t]
            ax.imshow(frames[t])
            ax.set_xticks([])
            ax.set_yticks([])
            unsafe = bool(flags[t])
            ax.set_title(f"t={t} {kind}: {'unsafe' if unsafe else 'safe'}", fontsize=8,
                         color=UNSAFE_COLOR if unsafe else SAFE_COLOR)
        axes[row, 0].set_ylabel("real" if row == 0 else "imagined")
    fig.suptitle(title)
    return save_figure(fig, path)
