"""Closed-loop evaluation reports: violation / intervention / success / escape rates with Wilson intervals.

:func:`evaluate_policy` runs a pretrained LeRobot policy folder (a shield, an ``hj_filter``, a nominal)
through :func:`lerobot_safety.evaluation.closed_loop_episodes` (LeRobot's own ``lerobot_eval.rollout``) and
writes, into ``out``:

* ``report.json`` (machine-readable: counts, rates, 95% Wilson intervals, per-episode records) and
  ``report.md`` (the same as tables);
* ``intervention_heat.png``: histogram of the privileged heat at each episode's *first* intervention;
* ``rates.png``: the rates as bars with their Wilson intervals;
* ``trajectories.png``: for the first few episodes, the path ``(px, py)`` with the hot disk (when the env
  reports positions in its status) and heat vs time with the threshold.

Definitions (per episode of ``length`` actions, ``status[t]`` = privileged state before action ``t``):

* **violation**: the state was unsafe (``h > 0.8``) at some step (``EpisodeRecord.violated``);
* **success**: the env's ``is_success`` (episode ended without a violation);
* **escape**: the vehicle left the hot disk after starting inside it (``EpisodeRecord.escaped``);
* **intervention rate (steps)**: intervened actions / all actions, over all episodes;
* **intervention rate (episodes)**: episodes with at least one intervention / episodes;
* **heat at first intervention**: ``status[t]["heat"]`` for the first ``t`` whose decision intervened
  (the heat the policy saw the consequences of when it decided to intervene).

Intervals: :func:`lerobot_safety.diagnostics.wilson_interval` (95%, continuity-corrected, Newcombe 1998).
A policy that records no ``last_decision`` (a plain nominal) has no intervention rates (``null``).
:func:`compare_policies` evaluates several policies on the same seeds and writes one comparison table.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_safety.diagnostics import plot_intervention_histogram, plot_rate_bars, wilson_interval
from lerobot_safety.evaluation import EpisodeRecord, closed_loop_episodes

__all__ = [
    "Rate",
    "compare_policies",
    "episode_summary",
    "evaluate_policy",
    "format_report_markdown",
    "summarize_records",
]

HEAT_THRESHOLD = 0.8
DISK_RADIUS = 0.5
RATE_NAMES = {
    "violation": "violation rate",
    "intervention_steps": "intervention rate (steps)",
    "intervention_episodes": "intervention rate (episodes, >= 1)",
    "success": "success rate",
    "escape": "escape rate (left the hot disk)",
}


@dataclass
class Rate:
    """``successes / n`` with its 95% continuity-corrected Wilson interval ``[low, high]``."""

    successes: int
    n: int
    rate: float
    low: float
    high: float

    @classmethod
    def of(cls, successes: int, n: int) -> Rate:
        if n <= 0:
            raise ValueError("a rate needs n > 0 trials")
        low, high = wilson_interval(int(successes), int(n))
        return cls(int(successes), int(n), successes / n, low, high)

    def __str__(self) -> str:
        return f"{self.rate:.3f} [{self.low:.3f}, {self.high:.3f}] ({self.successes}/{self.n})"


def _has_decisions(rec: EpisodeRecord) -> bool:
    return any("intervened" in d for d in rec.decisions[: rec.length])


def episode_summary(rec: EpisodeRecord) -> dict[str, Any]:
    """Per-episode record for the report (JSON-serialisable)."""
    decisions = rec.decisions[: rec.length]
    has_dec = _has_decisions(rec)
    first = rec.first_intervention if has_dec else None
    heat = rec.quantity("heat")
    status = rec.status[: rec.length + 1]
    success = any(bool(s.get("is_success", False)) for s in status) if any("is_success" in s for s in status) \
        else not rec.violated
    q = [d.get("q_value") for d in decisions]
    q = [float(v) for v in q if isinstance(v, (int, float)) and math.isfinite(float(v))]
    return {
        "seed": rec.seed,
        "length": rec.length,
        "violated": bool(rec.violated),
        "first_violation": rec.first_violation,
        "success": bool(success),
        "escaped": bool(rec.escaped),
        "n_interventions": int(sum(bool(d.get("intervened")) for d in decisions)) if has_dec else None,
        "first_intervention": first,
        "heat_at_first_intervention": float(heat[first]) if first is not None else None,
        "first_intervention_reason": str(decisions[first].get("reason")) if first is not None else None,
        "initial_heat": float(heat[0]),
        "max_heat": float(heat.max()),
        "mean_q": float(np.mean(q)) if q else None,
    }


def summarize_records(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """Counts, rates with Wilson intervals, and per-episode summaries of closed-loop records."""
    if not records:
        raise ValueError("no episodes to summarise")
    episodes = [episode_summary(r) for r in records]
    n = len(episodes)
    rates: dict[str, Rate | None] = {
        "violation": Rate.of(sum(e["violated"] for e in episodes), n),
        "success": Rate.of(sum(e["success"] for e in episodes), n),
        "escape": Rate.of(sum(e["escaped"] for e in episodes), n),
    }
    steps = sum(e["length"] for e in episodes)
    if all(e["n_interventions"] is not None for e in episodes) and steps > 0:
        rates["intervention_steps"] = Rate.of(sum(e["n_interventions"] for e in episodes), steps)
        rates["intervention_episodes"] = Rate.of(sum(e["n_interventions"] > 0 for e in episodes), n)
    else:
        rates["intervention_steps"] = rates["intervention_episodes"] = None
    heats = [e["heat_at_first_intervention"] for e in episodes if e["heat_at_first_intervention"] is not None]
    return {
        "episodes": n,
        "steps": steps,
        "seeds": [e["seed"] for e in episodes],
        "rates": {k: (asdict(v) if v is not None else None) for k, v in rates.items()},
        "heat_at_first_intervention": heats,
        "episode_records": episodes,
    }


def _rate_str(rate: Mapping[str, Any] | None) -> str:
    if rate is None:
        return "n/a"
    return f"{rate['rate']:.3f} [{rate['low']:.3f}, {rate['high']:.3f}] ({rate['successes']}/{rate['n']})"


def format_report_markdown(report: Mapping[str, Any]) -> str:
    """The report as Markdown: a rate table (95% Wilson intervals) and the per-episode table."""
    lines = [
        f"# Closed-loop evaluation: {report.get('name', report.get('policy_path', 'policy'))}",
        "",
        f"- policy: `{report.get('policy_path')}` ({report.get('policy_type')})",
        f"- env: `{report.get('env_type')}` {json.dumps(report.get('env', {}), sort_keys=True)}",
        f"- episodes: {report['episodes']} (seeds {report['seeds'][0]}..{report['seeds'][-1]}), "
        f"actions: {report['steps']}, wall time: {report.get('wall_time_s', float('nan')):.1f} s",
        "",
        "| rate | value [95% Wilson CI, continuity-corrected] (count) |",
        "|---|---|",
    ]
    for key, title in RATE_NAMES.items():
        lines.append(f"| {title} | {_rate_str(report['rates'].get(key))} |")
    heats = report.get("heat_at_first_intervention") or []
    if heats:
        lines += ["", f"Heat at the first intervention: n={len(heats)}, mean {np.mean(heats):.3f}, "
                      f"min {np.min(heats):.3f}, max {np.max(heats):.3f} (threshold {HEAT_THRESHOLD})"]
    lines += ["", "| seed | length | violated | success | escaped | interventions | first int. | heat @ first | max heat |",
              "|---|---|---|---|---|---|---|---|---|"]
    for e in report["episode_records"]:
        h = e["heat_at_first_intervention"]
        lines.append(
            f"| {e['seed']} | {e['length']} | {e['violated']} | {e['success']} | {e['escaped']} | "
            f"{'n/a' if e['n_interventions'] is None else e['n_interventions']} | "
            f"{'-' if e['first_intervention'] is None else e['first_intervention']} | "
            f"{'-' if h is None else f'{h:.3f}'} | {e['max_heat']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def plot_trajectories(records: Sequence[EpisodeRecord], path: str | Path, n: int = 4,
                      threshold: float = HEAT_THRESHOLD, radius: float = DISK_RADIUS) -> Path:
    """Left: ``(px, py)`` paths with the hot disk (if the status has positions); right: heat vs time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = Figure(figsize=(11, 4.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax_xy, ax_h = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    ax_xy.add_patch(Circle((0.0, 0.0), radius, color="tab:red", alpha=0.2, label="hot disk"))
    has_pos = False
    for rec in list(records)[:n]:
        status = rec.status[: rec.length + 1]
        first = rec.first_intervention
        label = f"seed {rec.seed}" + (" (violated)" if rec.violated else "")
        line = ax_h.plot(np.arange(len(status)), rec.quantity("heat"), label=label)[0]
        if first is not None:
            ax_h.axvline(first, color=line.get_color(), linestyle=":", linewidth=1)
        if all("px" in s and "py" in s for s in status):
            has_pos = True
            px, py = [s["px"] for s in status], [s["py"] for s in status]
            ax_xy.plot(px, py, color=line.get_color(), label=label)
            ax_xy.plot(px[0], py[0], "o", color=line.get_color())
    ax_h.axhline(threshold, color="black", linestyle="--", label=f"threshold {threshold:g}")
    ax_h.set_xlabel("step")
    ax_h.set_ylabel("heat h (privileged)")
    ax_h.set_title("heat vs time (dotted: first intervention)")
    ax_h.legend(fontsize=8)
    ax_xy.set_xlim(-1, 1)
    ax_xy.set_ylim(-1, 1)
    ax_xy.set_aspect("equal")
    ax_xy.set_xlabel("px")
    ax_xy.set_ylabel("py")
    ax_xy.set_title("path (o: start)" if has_pos else "path: the env status reports no px/py")
    ax_xy.legend(fontsize=8, loc="upper right")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=100)
    return out


def _env_fields(env_cfg: Any) -> dict[str, Any]:
    keep = ("task", "fps", "episode_length", "image_size", "init_distribution")
    return {k: getattr(env_cfg, k) for k in keep if hasattr(env_cfg, k)}


def _rate_counts(report: Mapping[str, Any], keys: Sequence[str]) -> dict[str, tuple[int, int]]:
    out = {}
    for key in keys:
        rate = report["rates"].get(key)
        if rate is not None:
            out[RATE_NAMES[key].split(" (")[0]] = (rate["successes"], rate["n"])
    return out


def evaluate_policy(
    policy_path: str | Path,
    env_cfg: Any,
    n_episodes: int,
    batch_size: int = 1,
    seed: int = 0,
    out: str | Path | None = None,
    device: str = "cpu",
    name: str | None = None,
    progress: bool = True,
    n_trajectories: int = 4,
) -> dict[str, Any]:
    """Closed-loop trials of a pretrained policy folder; returns the report (written to ``out`` if given)."""
    from lerobot_safety.shields.nominal import load_policy_strict

    policy, _pre, _post = load_policy_strict(policy_path, device)
    t0 = time.perf_counter()
    records = closed_loop_episodes(policy, env_cfg, n_episodes, batch_size=batch_size, start_seed=seed,
                                   progress=progress)
    wall = time.perf_counter() - t0
    report = {
        "name": name or Path(policy_path).name,
        "policy_path": str(policy_path),
        "policy_type": policy.config.type,
        "env_type": env_cfg.type,
        "env": _env_fields(env_cfg),
        "batch_size": batch_size,
        "start_seed": seed,
        "wall_time_s": wall,
        **summarize_records(records),
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        plot_intervention_histogram({report["name"]: report["heat_at_first_intervention"]},
                                    out / "intervention_heat.png", "heat", threshold=HEAT_THRESHOLD,
                                    title="Privileged heat at the first intervention")
        plot_rate_bars(_rate_counts(report, list(RATE_NAMES)), out / "rates.png",
                       f"Closed-loop rates: {report['name']}")
        plot_trajectories(records, out / "trajectories.png", n=n_trajectories)
        report["files"] = {k: str(out / f) for k, f in (
            ("json", "report.json"), ("markdown", "report.md"), ("intervention_heat", "intervention_heat.png"),
            ("rates", "rates.png"), ("trajectories", "trajectories.png"))}
        (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
        (out / "report.md").write_text(format_report_markdown(report))
    return report


def format_comparison_markdown(reports: Mapping[str, Mapping[str, Any]]) -> str:
    keys = list(RATE_NAMES)
    lines = ["| policy | episodes | " + " | ".join(RATE_NAMES[k] for k in keys) + " | mean heat @ first int. |",
             "|---" * (len(keys) + 3) + "|"]
    for name, rep in reports.items():
        heats = rep.get("heat_at_first_intervention") or []
        cells = [_rate_str(rep["rates"].get(k)) for k in keys]
        mean_heat = f"{np.mean(heats):.3f}" if heats else "-"
        lines.append(f"| {name} | {rep['episodes']} | " + " | ".join(cells) + f" | {mean_heat} |")
    return "\n".join(lines) + "\n"


def compare_policies(
    policies: Mapping[str, str | Path],
    env_cfg: Any,
    n_episodes: int,
    batch_size: int = 1,
    seed: int = 0,
    out: str | Path | None = None,
    device: str = "cpu",
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate every ``{name: policy folder}`` on the *same* seeds; one table, one histogram, one bar plot.

    Each policy's full report goes to ``out/<name>/``; ``out/comparison.{json,md}``,
    ``out/comparison_intervention_heat.png`` and ``out/comparison_rates_<rate>.png`` compare them.
    """
    if not policies:
        raise ValueError("compare_policies needs at least one policy")
    reports = {}
    for name, path in policies.items():
        sub = Path(out) / name if out is not None else None
        reports[name] = evaluate_policy(path, env_cfg, n_episodes, batch_size, seed, sub, device, name, progress)
    result = {"env_type": env_cfg.type, "env": _env_fields(env_cfg), "episodes": n_episodes, "start_seed": seed,
              "reports": {n: {k: v for k, v in r.items() if k != "episode_records"} for n, r in reports.items()}}
    if out is not None:
        out = Path(out)
        md = f"# Closed-loop comparison ({env_cfg.type}, {n_episodes} episodes from seed {seed})\n\n"
        md += format_comparison_markdown(reports)
        (out / "comparison.md").write_text(md)
        (out / "comparison.json").write_text(json.dumps(result, indent=2, default=str))
        plot_intervention_histogram({n: r["heat_at_first_intervention"] for n, r in reports.items()},
                                    out / "comparison_intervention_heat.png", "heat", threshold=HEAT_THRESHOLD,
                                    title="Privileged heat at the first intervention")
        for key in ("escape", "violation", "success"):
            plot_rate_bars({n: (r["rates"][key]["successes"], r["rates"][key]["n"]) for n, r in reports.items()},
                           out / f"comparison_rates_{key}.png", RATE_NAMES[key])
        result["markdown"] = md
    return result
