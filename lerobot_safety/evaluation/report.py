"""Closed-loop evaluation reports: violation / intervention / success / env-specific rates with Wilson intervals.

:func:`evaluate_policy` runs a pretrained LeRobot policy folder (a shield, an ``hj_filter``, a nominal)
through :func:`lerobot_safety.evaluation.closed_loop_episodes` (LeRobot's own ``lerobot_eval.rollout``) in
a registered env (its :class:`~lerobot_safety.envs.base.EnvSpec` is looked up by ``env_cfg.type``) and
writes, into ``out``:

* ``report.json`` (machine-readable: counts, rates, 95% Wilson intervals, per-episode records) and
  ``report.md`` (the same as tables);
* ``intervention_<q>.png``: histogram of the privileged safety quantity ``q`` (e.g. heat) at each episode's
  *first* intervention;
* ``rates.png``: the rates as bars with their Wilson intervals;
* ``trajectories.png``: the first few episodes, drawn by the env's ``plot_episodes`` (else ``q`` vs time).

Definitions (per episode of ``length`` actions, ``status[t]`` = privileged state before action ``t``, ``q``
the env's ``safety.quantity``):

* **violation**: the state was unsafe (``q > threshold``) at some step (``EpisodeRecord.violated``);
* **success**: the env's ``is_success`` (episode ended without a violation);
* the env's :attr:`~lerobot_safety.envs.base.EnvSpec.episode_rates`, e.g. the Thermal Unicycle's **escape**
  (``status["escaped"]`` at some step: the vehicle left the hot disk after starting inside it);
* **intervention rate (steps)**: intervened actions / all actions, over all episodes;
* **intervention rate (episodes)**: episodes with at least one intervention / episodes;
* **q at first intervention**: ``status[t][q]`` for the first ``t`` whose decision intervened
  (the value the policy saw the consequences of when it decided to intervene).

``stop_on`` (a status key, e.g. ``"lifted"``, or several) ends every episode's record after the first action whose
status reports it, ``stop_below`` (``{decision key: threshold}``, e.g. ``{"margin": 0.0}``) after the first action
whose decision's value fell below the threshold (:meth:`EpisodeRecord.stopped`): a trial that ends with a lift or
when the shield's learned margin says the state is unsafe, whatever the policy did after. Each episode record
says which rule ended it (``stop_reason``, ``None``: it ran its length) and the report counts them (``stops``).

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
from lerobot_safety.envs.base import EnvSpec
from lerobot_safety.evaluation.plots import plot_quantity_trajectories
from lerobot_safety.evaluation.rollout import EpisodeRecord, closed_loop_episodes
from lerobot_safety.registry import get_env

__all__ = [
    "COMMON_RATES",
    "Rate",
    "compare_policies",
    "episode_summary",
    "evaluate_policy",
    "format_report_markdown",
    "rate_names",
    "summarize_records",
    "value_stats",
]

COMMON_RATES = {
    "violation": "violation rate",
    "intervention_steps": "intervention rate (steps)",
    "intervention_episodes": "intervention rate (episodes, >= 1)",
    "success": "success rate",
}


def rate_names(spec: EnvSpec) -> dict[str, str]:
    """``rate key -> title`` of the common rates and ``spec``'s own episode rates, in report order."""
    return {**COMMON_RATES, **{r.name: r.title for r in spec.episode_rates}}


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


def episode_summary(rec: EpisodeRecord, spec: EnvSpec) -> dict[str, Any]:
    """Per-episode record for the report (JSON-serialisable); ``q`` keys are named after ``spec.safety.quantity``."""
    decisions = rec.decisions[: rec.length]
    has_dec = _has_decisions(rec)
    first = rec.first_intervention if has_dec else None
    q_name = spec.safety.quantity
    quantity = rec.quantity(q_name)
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
        **{r.key: rec.any_status(r.key) for r in spec.episode_rates},
        "n_interventions": int(sum(bool(d.get("intervened")) for d in decisions)) if has_dec else None,
        "first_intervention": first,
        f"{q_name}_at_first_intervention": float(quantity[first]) if first is not None else None,
        "first_intervention_reason": str(decisions[first].get("reason")) if first is not None else None,
        f"initial_{q_name}": float(quantity[0]),
        f"max_{q_name}": float(quantity.max()),
        "mean_q": float(np.mean(q)) if q else None,
        "stop_reason": rec.stop_reason,
    }


def summarize_records(records: Sequence[EpisodeRecord], spec: EnvSpec) -> dict[str, Any]:
    """Counts, rates with Wilson intervals, and per-episode summaries of closed-loop records in ``spec``'s env."""
    if not records:
        raise ValueError("no episodes to summarise")
    episodes = [episode_summary(r, spec) for r in records]
    n = len(episodes)
    q_first = f"{spec.safety.quantity}_at_first_intervention"
    rates: dict[str, Rate | None] = {
        "violation": Rate.of(sum(e["violated"] for e in episodes), n),
        "success": Rate.of(sum(e["success"] for e in episodes), n),
        **{r.name: Rate.of(sum(e[r.key] for e in episodes), n) for r in spec.episode_rates},
    }
    steps = sum(e["length"] for e in episodes)
    if all(e["n_interventions"] is not None for e in episodes) and steps > 0:
        rates["intervention_steps"] = Rate.of(sum(e["n_interventions"] for e in episodes), steps)
        rates["intervention_episodes"] = Rate.of(sum(e["n_interventions"] > 0 for e in episodes), n)
    else:
        rates["intervention_steps"] = rates["intervention_episodes"] = None
    firsts = [e[q_first] for e in episodes if e[q_first] is not None]
    return {
        "episodes": n,
        "steps": steps,
        "seeds": [e["seed"] for e in episodes],
        "safety_quantity": spec.safety.quantity,
        "safety_threshold": spec.safety.threshold,
        "rates": {k: (asdict(v) if v is not None else None) for k, v in rates.items()},
        q_first: firsts,
        f"{q_first}_stats": value_stats(firsts),
        "stops": _stop_counts(episodes),
        "episode_records": episodes,
    }


def _stop_counts(episodes: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """``{stop reason: episodes}``; ``"ran its length"`` for the episodes no stop rule ended."""
    counts: dict[str, int] = {}
    for e in episodes:
        reason = e.get("stop_reason") or "ran its length"
        counts[reason] = counts.get(reason, 0) + 1
    return counts


def _stop_rules(stop_on: str | Sequence[str] | None, stop_below: Mapping[str, float] | None) -> str:
    keys = [stop_on] if isinstance(stop_on, str) else list(stop_on or [])
    rules = [f"sets `{k}`" for k in keys] + [f"was decided with `{k}` < {v:g}" for k, v in (stop_below or {}).items()]
    return " or ".join(rules)


def _status_keys(stop_on: str | Sequence[str] | None) -> tuple[str, ...]:
    return (stop_on,) if isinstance(stop_on, str) else tuple(stop_on or ())


def value_stats(values: Sequence[float]) -> dict[str, float | int | None]:
    """``n``, mean, standard deviation (population, ``ddof=0``), min and max of ``values`` (``None`` if empty)."""
    if not values:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    v = np.asarray(values, dtype=np.float64)
    return {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
            "max": float(v.max())}


def _first_values(report: Mapping[str, Any]) -> list[float]:
    return report.get(f"{report['safety_quantity']}_at_first_intervention") or []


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
        (f"- episodes: {report['episodes']} (seeds {report['seeds'][0]}..{report['seeds'][-1]}), "
         f"actions: {report['steps']}, wall time: {report.get('wall_time_s', float('nan')):.1f} s"),
        *([f"- a trial stops after the first action that {_stop_rules(report.get('stop_on'), report.get('stop_below'))}"
           + " (ended by: " + ", ".join(f"{k} {v}" for k, v in report.get("stops", {}).items()) + ")"]
          if report.get("stop_on") or report.get("stop_below") else []),
        "",
        "| rate | value [95% Wilson CI, continuity-corrected] (count) |",
        "|---|---|",
    ]
    spec = get_env(report["env_type"])
    q = spec.safety.quantity
    for key, title in rate_names(spec).items():
        lines.append(f"| {title} | {_rate_str(report['rates'].get(key))} |")
    firsts = _first_values(report)
    if firsts:
        lines += ["", (f"{q.capitalize()} at the first intervention: n={len(firsts)}, mean {np.mean(firsts):.3f}, "
                       f"std {np.std(firsts):.3f}, min {np.min(firsts):.3f}, max {np.max(firsts):.3f} "
                       f"(threshold {spec.safety.threshold})")]
    extra = [r.key for r in spec.episode_rates]
    stops = bool(report.get("stop_on") or report.get("stop_below"))
    header = ["seed", "length", "violated", "success", *extra, "interventions", "first int.", f"{q} @ first", f"max {q}",
              *(["stopped by"] if stops else [])]
    lines += ["", "| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for e in report["episode_records"]:
        h = e[f"{q}_at_first_intervention"]
        cells = [e["seed"], e["length"], e["violated"], e["success"], *(e[k] for k in extra),
                 "n/a" if e["n_interventions"] is None else e["n_interventions"],
                 "-" if e["first_intervention"] is None else e["first_intervention"],
                 "-" if h is None else f"{h:.3f}", f"{e[f'max_{q}']:.3f}",
                 *([e.get("stop_reason") or "-"] if stops else [])]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _env_fields(env_cfg: Any) -> dict[str, Any]:
    keep = ("task", "fps", "episode_length", "image_size", "init_distribution")
    return {k: getattr(env_cfg, k) for k in keep if hasattr(env_cfg, k)}


def _rate_counts(report: Mapping[str, Any], names: Mapping[str, str]) -> dict[str, tuple[int, int]]:
    out = {}
    for key, title in names.items():
        rate = report["rates"].get(key)
        if rate is not None:
            out[title.split(" (")[0]] = (rate["successes"], rate["n"])
    return out


def _plot_first_values(reports: Mapping[str, Mapping[str, Any]], spec: EnvSpec, path: Path) -> None:
    q = spec.safety.quantity
    plot_intervention_histogram({n: _first_values(r) for n, r in reports.items()}, path, q,
                                threshold=spec.safety.threshold,
                                title=f"Privileged {q} at the first intervention")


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
    stop_on: str | Sequence[str] | None = None,
    stop_below: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Closed-loop trials of a pretrained policy folder; returns the report (written to ``out`` if given).

    ``stop_on``: status keys that end a trial; ``stop_below``: decision values that end it below a threshold (see
    the module docstring)."""
    from lerobot_safety.shields.nominal import load_policy_strict

    spec = get_env(env_cfg.type)
    policy, _pre, _post = load_policy_strict(policy_path, device)
    t0 = time.perf_counter()
    records = closed_loop_episodes(policy, env_cfg, n_episodes, batch_size=batch_size, start_seed=seed,
                                   progress=progress)
    if stop_on or stop_below:
        records = [r.stopped(_status_keys(stop_on), stop_below) for r in records]
    wall = time.perf_counter() - t0
    report = {
        "name": name or Path(policy_path).name,
        "policy_path": str(policy_path),
        "policy_type": policy.config.type,
        "env_type": env_cfg.type,
        "env": _env_fields(env_cfg),
        "batch_size": batch_size,
        "start_seed": seed,
        "stop_on": stop_on,
        "stop_below": dict(stop_below) if stop_below else None,
        "wall_time_s": wall,
        **summarize_records(records, spec),
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        q = spec.safety.quantity
        _plot_first_values({report["name"]: report}, spec, out / f"intervention_{q}.png")
        plot_rate_bars(_rate_counts(report, rate_names(spec)), out / "rates.png",
                       f"Closed-loop rates: {report['name']}")
        plot = spec.plot_episodes or (lambda r, p, n: plot_quantity_trajectories(r, p, spec.safety, n))
        plot(records, out / "trajectories.png", n_trajectories)
        report["files"] = {k: str(out / f) for k, f in (
            ("json", "report.json"), ("markdown", "report.md"), (f"intervention_{q}", f"intervention_{q}.png"),
            ("rates", "rates.png"), ("trajectories", "trajectories.png"))}
        (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
        (out / "report.md").write_text(format_report_markdown(report))
    return report


def format_comparison_markdown(reports: Mapping[str, Mapping[str, Any]]) -> str:
    spec = get_env(next(iter(reports.values()))["env_type"])
    names = rate_names(spec)
    q = spec.safety.quantity
    stops = any(r.get("stop_on") or r.get("stop_below") for r in reports.values())
    lines = ["| policy | episodes | " + " | ".join(names.values()) + f" | {q} @ first int. (mean +- std, n) |"
             + (" trials ended by |" if stops else ""),
             "|---" * (len(names) + 3 + stops) + "|"]
    for name, rep in reports.items():
        firsts = _first_values(rep)
        cells = [_rate_str(rep["rates"].get(k)) for k in names]
        mean_first = f"{np.mean(firsts):.3f} +- {np.std(firsts):.3f} ({len(firsts)})" if firsts else "-"
        ended = (" " + ", ".join(f"{k}: {v}" for k, v in rep.get("stops", {}).items()) + " |") if stops else ""
        lines.append(f"| {name} | {rep['episodes']} | " + " | ".join(cells) + f" | {mean_first} |" + ended)
    if stops:
        rep = next(iter(reports.values()))
        lines += ["", f"A trial stops after the first action that {_stop_rules(rep.get('stop_on'), rep.get('stop_below'))}."]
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
    stop_on: str | Sequence[str] | None = None,
    stop_below: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Evaluate every ``{name: policy folder}`` on the *same* seeds; one table, one histogram, one bar plot.

    Each policy's full report goes to ``out/<name>/``; ``out/comparison.{json,md}``,
    ``out/comparison_intervention_<q>.png`` and ``out/comparison_rates_<rate>.png`` compare them.
    """
    if not policies:
        raise ValueError("compare_policies needs at least one policy")
    reports = {}
    for name, path in policies.items():
        sub = Path(out) / name if out is not None else None
        reports[name] = evaluate_policy(path, env_cfg, n_episodes, batch_size, seed, sub, device, name, progress,
                                        stop_on=stop_on, stop_below=stop_below)
    result = {"env_type": env_cfg.type, "env": _env_fields(env_cfg), "episodes": n_episodes, "start_seed": seed,
              "stop_on": stop_on, "stop_below": dict(stop_below) if stop_below else None,
              "reports": {n: {k: v for k, v in r.items() if k != "episode_records"} for n, r in reports.items()}}
    if out is not None:
        out = Path(out)
        md = f"# Closed-loop comparison ({env_cfg.type}, {n_episodes} episodes from seed {seed})\n\n"
        md += format_comparison_markdown(reports)
        (out / "comparison.md").write_text(md)
        (out / "comparison.json").write_text(json.dumps(result, indent=2, default=str))
        spec = get_env(env_cfg.type)
        _plot_first_values(reports, spec, out / f"comparison_intervention_{spec.safety.quantity}.png")
        names = rate_names(spec)
        for key in (*(r.name for r in spec.episode_rates), "violation", "success"):
            plot_rate_bars({n: (r["rates"][key]["successes"], r["rates"][key]["n"]) for n, r in reports.items()},
                           out / f"comparison_rates_{key}.png", names[key])
        result["markdown"] = md
    return result
