"""Prediction horizon: how far ahead a world model sees a failure coming (``lerobot-safety diagnose horizon``).

For held-out dataset states and one fixed action sequence per state, two times to failure, in env steps:

* **imagined**: filter the ``history`` world-model steps that end at the state (frames ``frame_skip`` apart,
  as in training), imagine under the sequence's world-model actions
  (:func:`~lerobot_safety.world_models.base.subsample_actions`) and take the first step whose margin is
  negative, times ``frame_skip`` (``0`` if the filtered latent is unsafe already); the model imagines
  ``ceil(env_horizon / frame_skip)`` steps;
* **true**: reset the env to the recorded state (``reset(options=...)``, see :func:`default_reset_options`)
  and run the same env actions until the env's safety quantity crosses its threshold (``EnvSpec.safety``).

Action sequences (:data:`ACTION_SOURCES`): ``"zero"`` is the all-zero env action at every step;
``"constant:<a1>,<a2>,..."`` one env action (env units, within the env's action space) at every step, e.g.
``constant:0,-2`` (brake) or ``constant:1.1,0`` (turn) in the Thermal Unicycle; ``"demo:<name>"`` drives the
env's demonstrator ``<name>`` (``EnvSpec.demonstrators``, with options) closed loop in the true env from the
state and records its actions, which the world model then imagines open loop.

Metrics per model (:func:`horizon_metrics`), over the starts whose truth crosses within the model's imagined
span (``crossing``): the median signed and absolute relative error ``(T_pred - T_true) / T_true`` of the
predicted ones; ``too_late``: the fraction whose first predicted unsafe world-model step comes after the first
world-model step at or after the true crossing (``ceil(T_true / k)``), never predicted included; ``never``:
the fraction not predicted within the imagined horizon. Over the starts that stay safe: ``false_alarm``, the
fraction predicted to fail; over all uncensored starts: ``alarm_at_start``, the fraction whose filtered latent is
unsafe already (a step-0 prediction: the margin head's error at the state, not imagination). A start whose env terminates (e.g. leaves the valid state space) before the span
ends without crossing is censored and left out.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from lerobot_safety.diagnostics.frames import SafetyFrames, load_safety_frames, open_dataset, resolve_episodes
from lerobot_safety.diagnostics.io import fmt, write_json
from lerobot_safety.diagnostics.models import (
    WorldModel,
    as_world_model,
    check_frames,
    model_inputs,
    to_model_actions,
    unique_names,
)
from lerobot_safety.diagnostics.plots import new_figure, save_figure
from lerobot_safety.world_models.base import subsample_actions, wm_frame_offsets

logger = logging.getLogger(__name__)

__all__ = ["ACTION_SOURCES", "TrueRollouts", "constant_action", "default_reset_options", "diagnose_horizon",
           "env_spec_of", "horizon_markdown", "horizon_metrics", "imagined_steps_to_failure", "true_rollouts"]

ACTION_SOURCES = ("zero", "constant:<a1>,<a2>,...", "demo:<name>")


def default_reset_options(state: np.ndarray | None, env_state: np.ndarray | None) -> dict[str, Any]:
    """``reset`` options that put an env in a recorded frame's state: ``{"state": concat(state, env_state)}``
    (the Thermal Unicycle's ``(px, py, theta, v) + (heat,)``). An env whose state is laid out differently
    registers its own as ``EnvSpec.extra["reset_options"]``."""
    parts = [np.asarray(x, dtype=np.float64).reshape(-1) for x in (state, env_state) if x is not None]
    if not parts:
        raise ValueError("the dataset records neither observation.state nor observation.environment_state: "
                         "no state to reset the env to")
    return {"state": np.concatenate(parts)}


def env_spec_of(dataset_meta: Any, env: str | None = None):
    """The :class:`~lerobot_safety.envs.base.EnvSpec` named ``env``, else the one whose ``robot_type`` recorded
    the dataset."""
    import lerobot_safety.envs  # noqa: F401  (the built-in envs register at import)
    from lerobot_safety.registry import ENVS, get_env

    if env is not None:
        return get_env(env)
    robot = getattr(dataset_meta, "robot_type", None)
    found = [ENVS.get(n) for n in ENVS if ENVS.get(n).robot_type == robot]
    if len(found) != 1:
        raise ValueError(f"cannot tell the env of a dataset of robot_type {robot!r} (envs: {sorted(ENVS)}); "
                         "pass --env")
    return found[0]


def constant_action(spec: Any, source: str) -> np.ndarray:
    """The env action of a ``"zero"`` or ``"constant:<a1>,<a2>,..."`` source (one finite value per action)."""
    n_act = len(spec.action_names)
    if source == "zero":
        return np.zeros(n_act, dtype=np.float32)
    text = source.removeprefix("constant:")
    try:
        action = np.array([float(v) for v in text.split(",")], dtype=np.float32)
    except ValueError:
        raise ValueError(f"action source {source!r}: give one number per action {tuple(spec.action_names)}, "
                         f"comma-separated, e.g. constant:{','.join(['0'] * n_act)}") from None
    if action.shape != (n_act,) or not np.isfinite(action).all():
        raise ValueError(f"action source {source!r} gives {len(action)} value(s); the env's actions are "
                         f"{tuple(spec.action_names)}: give {n_act} finite numbers")
    return action


def _policy(spec: Any, source: str, seed: int, options: Mapping[str, Any]) -> Callable[[Any, Any], np.ndarray]:
    if source == "zero" or source.startswith("constant:"):
        action = constant_action(spec, source)
        return lambda obs, info: action
    if source.startswith("demo:"):
        return spec.demonstrator(source.removeprefix("demo:"), seed, **dict(options))
    raise ValueError(f"unknown action source {source!r}; choose one of {ACTION_SOURCES}")


@dataclass
class TrueRollouts:
    """The env from recorded states under one action source.

    Attributes:
        rows: ``[N]`` frame rows of the start states.
        steps_to_failure: ``[N]`` first env step (``>= 1``) after which the safety quantity is unsafe; ``-1``:
            none within the rollout.
        steps_run: ``[N]`` env steps run (less than the horizon iff the env terminated).
        actions: ``[N, T, A]`` the env actions (env units); after a termination the last one repeats.
        quantity: ``[N]`` the safety quantity right after the reset.
    """

    rows: np.ndarray
    steps_to_failure: np.ndarray
    steps_run: np.ndarray
    actions: np.ndarray
    quantity: np.ndarray


def true_rollouts(spec: Any, frames: SafetyFrames, rows: Sequence[int], source: str, env_steps: int, *,
                  options: Mapping[str, Any] | None = None, seed: int = 0, image_size: int = 16,
                  reset_options: Callable[[Any, Any], dict] | None = None, progress: bool = True) -> TrueRollouts:
    """Reset ``spec``'s env to the state of every frame in ``rows`` and run ``env_steps`` steps of ``source``."""
    rows = np.asarray(rows, dtype=np.int64)
    reset_options = reset_options or spec.extra.get("reset_options", default_reset_options)
    quantity_col = list(spec.env_state_names).index(spec.safety.quantity)
    env = spec.make_env(image_size, env_steps)
    n_act = len(spec.action_names)
    if source.startswith("constant:"):  # the env would clip it, and the world models would imagine another action
        action, space = constant_action(spec, source), env.action_space
        if not space.contains(action.astype(space.dtype)):
            env.close()
            raise ValueError(f"action source {source!r} lies outside the env's action space "
                             f"[{space.low.tolist()}, {space.high.tolist()}] ({tuple(spec.action_names)})")
    steps = np.full(len(rows), -1, dtype=np.int64)
    run = np.zeros(len(rows), dtype=np.int64)
    actions = np.zeros((len(rows), env_steps, n_act), dtype=np.float32)
    start_q = np.zeros(len(rows))
    try:
        for i, row in enumerate(tqdm(rows.tolist(), desc=f"true rollouts ({source})", unit="start",
                                     disable=not progress, leave=False)):
            state = None if frames.state is None else frames.state[row]
            env_state = None if frames.env_state is None else frames.env_state[row]
            obs, info = env.reset(seed=seed + i, options=reset_options(state, env_state))
            start_q[i] = float(info[spec.safety.quantity])
            if env_state is not None and not np.isclose(start_q[i], env_state[quantity_col], atol=1e-5):
                raise ValueError(f"the env reset to frame row {row} has {spec.safety.quantity} {start_q[i]}, the "
                                 f"dataset recorded {env_state[quantity_col]}: reset_options do not restore it")
            policy = _policy(spec, source, seed + i, options or {})
            for n in range(env_steps):
                a = np.asarray(policy(obs, info), dtype=np.float32).reshape(n_act)
                actions[i, n] = a
                obs, _, terminated, _truncated, info = env.step(a)
                run[i] = n + 1
                if steps[i] < 0 and bool(spec.safety.is_unsafe(info[spec.safety.quantity])):
                    steps[i] = n + 1
                if terminated:
                    actions[i, n + 1 :] = a
                    break
    finally:
        env.close()
    return TrueRollouts(rows, steps, run, actions, start_q)


@torch.no_grad()
def imagined_steps_to_failure(wm: WorldModel, frames: SafetyFrames, rows: Sequence[int], actions: np.ndarray,
                              history: int, batch_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """``(steps [N], margins [N, 1 + H])``: the world model's time to failure in env steps (``-1``: none within
    ``H = ceil(T / frame_skip)`` imagined steps) from each frame row under the env actions ``[N, T, A]``.

    ``margins[:, 0]`` is the margin of the filtered latent at the row, ``margins[:, j]`` that of imagined
    world-model step ``j``; the time is ``frame_skip`` times the first ``j`` with a negative margin."""
    check_frames(wm, frames)
    model = wm.eval().model
    k = int(model.frame_skip)
    rows = np.asarray(rows, dtype=np.int64)
    horizon = math.ceil(actions.shape[1] / k)
    windows = rows[:, None] + np.asarray(wm_frame_offsets(history, k, start=-(history - 1) * k))[None]
    if (windows < 0).any() or (frames.episode_index[windows.clip(0)] != frames.episode_index[rows][:, None]).any():
        raise ValueError(f"a start row has fewer than {history} world-model steps (frame_skip {k}) of its episode "
                         "before it")
    margins = []
    for s in range(0, len(rows), batch_size):
        w = windows[s : s + batch_size]
        obs, acts = model_inputs(wm, frames, w)
        latent = model.filter(obs, acts)[:, -1]
        env_actions = torch.from_numpy(actions[s : s + batch_size])
        state = None if frames.state is None else np.repeat(frames.state[rows[s : s + batch_size], None],
                                                             env_actions.shape[1], 1)
        wm_act = subsample_actions(to_model_actions(wm, env_actions, state), k, horizon)
        imagined = model.imagine(latent, wm_act, sample=False)
        margins.append(torch.cat([model.margin(latent)[:, None], model.margin(imagined)], 1).float().cpu())
    margin = torch.cat(margins).numpy() if margins else np.empty((0, horizon + 1), np.float32)
    unsafe = margin < 0
    first = np.where(unsafe.any(1), unsafe.argmax(1), -1)
    return np.where(first >= 0, first * k, -1), margin


def horizon_metrics(true_steps: np.ndarray, steps_run: np.ndarray, pred_steps: np.ndarray, frame_skip: int,
                    span: int) -> dict[str, Any]:
    """The metrics of the module docstring for one model: true and predicted env steps to failure (``-1``:
    none), the env steps each true rollout ran, the model's ``frame_skip`` and its imagined span in env steps."""
    true_steps, steps_run, pred_steps = (np.asarray(x, dtype=np.int64) for x in (true_steps, steps_run, pred_steps))
    crosses = (true_steps >= 1) & (true_steps <= span)
    censored = ~crosses & (steps_run < span)
    stays_safe = ~crosses & ~censored
    predicted = pred_steps >= 0
    both = crosses & predicted
    rel = (pred_steps[both] - true_steps[both]) / true_steps[both]
    late = crosses & (~predicted | (pred_steps // frame_skip > -(-true_steps // frame_skip)))
    n_cross, n_safe = int(crosses.sum()), int(stays_safe.sum())

    def frac(mask: np.ndarray, n: int) -> float | None:
        return float(mask.sum() / n) if n else None

    return {
        "frame_skip": int(frame_skip), "span_env_steps": int(span), "n_starts": len(true_steps),
        "n_crossing": n_cross, "n_safe": n_safe, "n_censored": int(censored.sum()),
        "median_rel_error": float(np.median(rel)) if rel.size else None,
        "median_abs_rel_error": float(np.median(np.abs(rel))) if rel.size else None,
        "too_late": frac(late, n_cross), "never": frac(crosses & ~predicted, n_cross),
        "false_alarm": frac(stays_safe & predicted, n_safe),
        "alarm_at_start": frac((pred_steps == 0) & ~censored, int((~censored).sum())),
        "median_true_steps": float(np.median(true_steps[crosses])) if n_cross else None,
        "median_pred_steps": float(np.median(pred_steps[both])) if both.any() else None,
    }


def horizon_markdown(metrics: Mapping[str, Mapping[str, Any]], title: str) -> str:
    lines = [f"### {title}", "",
             ("| model | frame_skip | imagined (env steps) | n crossing | median rel. error | median abs rel. error "
             "| too late | never | n safe | false alarm | alarm at start | censored |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in metrics.items():
        cols = [name, str(m["frame_skip"]), str(m["span_env_steps"]), str(m["n_crossing"]),
                fmt(m["median_rel_error"]), fmt(m["median_abs_rel_error"]), fmt(m["too_late"]), fmt(m["never"]),
                str(m["n_safe"]), fmt(m["false_alarm"]), fmt(m["alarm_at_start"]), str(m["n_censored"])]
        lines.append("| " + " | ".join(cols) + " |")
    lines += ["", ("Relative error (T_pred - T_true) / T_true in env steps (negative: predicted early) over the "
                  "crossing starts the model predicts; too late: predicted at a later world-model step than the first "
                  "one at or after the true crossing, or never; never: not predicted within the imagined span; alarm at "
                  "start: the filtered latent itself is unsafe (predicted at step 0), over all uncensored starts.")]
    return "\n".join(lines) + "\n"


def _plot(per_model: Mapping[str, Mapping[str, np.ndarray]], path: Path, title: str) -> Path:
    fig = new_figure(6.0, 5.0)
    ax = fig.add_subplot()
    top = max([int(d["span"]) for d in per_model.values()] + [1])
    never_y = 1.08 * top
    for i, (name, d) in enumerate(per_model.items()):
        t, p, color = d["true"], d["pred"], f"C{i}"
        crosses = (t >= 1) & (t <= d["span"])
        hit = crosses & (p >= 0)
        ax.scatter(t[hit], p[hit], s=14, alpha=0.6, color=color, label=f"{name} (k={d['frame_skip']})")
        miss = crosses & (p < 0)
        if miss.any():
            ax.scatter(t[miss], np.full(int(miss.sum()), never_y), marker="x", s=16, alpha=0.6, color=color,
                       label=f"{name}: never within {int(d['span'])}")
    ax.plot([0, top], [0, top], color="grey", linewidth=1, linestyle="--", label="imagined = true")
    ax.set_xlabel("true env steps to failure")
    ax.set_ylabel("imagined env steps to failure")
    ax.set_xlim(0, top * 1.02)
    ax.set_ylim(0, top * 1.12)
    ax.set_title(title)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def diagnose_horizon(
    dataset: Any,
    world_models: Sequence[WorldModel | str | Path],
    out_dir: str | Path,
    *,
    env: str | None = None,
    actions: str = "zero",
    options: Mapping[str, Any] | None = None,
    history: int = 3,
    env_horizon: int = 240,
    starts: int = 200,
    quantity_range: tuple[float, float] | None = None,
    repo_id: str | None = None,
    episodes: Sequence[int] | None = None,
    splits_file: str | Path | None = None,
    split: str = "test",
    seed: int = 0,
    device: str = "cpu",
    batch_size: int = 256,
    progress: bool = True,
) -> dict[str, Any]:
    """Imagined vs true time to failure of one or more world models on held-out states (module docstring).

    ``history``: filtered world-model steps before each start; ``env_horizon``: env steps each model imagines
    (``ceil(env_horizon / frame_skip)`` world-model steps); ``starts``: states drawn (``seed``) among the
    held-out frames that are safe, have ``history`` world-model steps of their episode before them and, with
    ``quantity_range``, a recorded safety quantity in ``[lo, hi]``. Writes ``horizon.json``, ``horizon.md`` and
    ``horizon_scatter.png`` to ``out_dir``; returns the JSON content.
    """
    if history < 1 or env_horizon < 1 or starts < 1:
        raise ValueError(f"history, env_horizon and starts must be >= 1; got {history}, {env_horizon}, {starts}")
    if not world_models:
        raise ValueError("diagnose horizon needs at least one world model")
    ds = open_dataset(dataset, repo_id)
    spec = env_spec_of(ds.meta, env)
    _policy(spec, actions, seed, options or {})  # a bad action source or demonstrator fails before any work
    models = [as_world_model(w, device) for w in world_models]
    unique_names(models)
    mods = sorted({m for wm in models for m in wm.image_inputs})
    available = sorted(int(e) for e in ds.meta.episodes["episode_index"])
    chosen, source = resolve_episodes(available, episodes=episodes, splits_file=splits_file, split=split,
                                      held_out=[wm.held_out_episodes for wm in models])
    frames = load_safety_frames(ds, episodes=chosen, modalities=mods, progress=progress)
    if frames.env_state is None:
        raise ValueError(f"{frames.root} records no observation.environment_state (the true safety quantity)")
    q = frames.env_state[:, list(spec.env_state_names).index(spec.safety.quantity)]
    need = max((history - 1) * int(wm.model.frame_skip) for wm in models)
    ok = (frames.frame_index >= need) & ~spec.safety.is_unsafe(q)
    if quantity_range is not None:
        lo, hi = quantity_range
        ok &= (q >= lo) & (q <= hi)
    candidates = np.flatnonzero(ok)
    if candidates.size == 0:
        raise ValueError(f"no held-out frame is a usable start (safe, {need} frames into its episode"
                         + (f", {spec.safety.quantity} in {list(quantity_range)}" if quantity_range else "") + ")")
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(candidates, size=min(starts, candidates.size), replace=False))
    spans = {wm.name: math.ceil(env_horizon / int(wm.model.frame_skip)) * int(wm.model.frame_skip) for wm in models}
    image_size = next(iter(frames.images.values())).shape[1] if frames.images else 16
    truth = true_rollouts(spec, frames, rows, actions, max(spans.values()), options=options, seed=seed,
                          image_size=image_size, progress=progress)
    out = Path(out_dir)
    result: dict[str, Any] = {
        "dataset": str(frames.root), "env": spec.name, "episodes": chosen, "episodes_source": source,
        "actions": actions, "options": dict(options or {}), "history": history, "env_horizon": env_horizon,
        "quantity": spec.safety.quantity, "threshold": spec.safety.threshold,
        "quantity_range": list(quantity_range) if quantity_range else None, "seed": seed,
        "starts": {"row": rows.tolist(), "episode": frames.episode_index[rows].tolist(),
                   "frame": frames.frame_index[rows].tolist(), "quantity": truth.quantity.tolist(),
                   "true_steps": truth.steps_to_failure.tolist(), "steps_run": truth.steps_run.tolist()},
        "models": {}, "plots": ["horizon_scatter.png"],
    }
    per_model, metrics = {}, {}
    for wm in models:
        k, span = int(wm.model.frame_skip), spans[wm.name]
        pred, _ = imagined_steps_to_failure(wm, frames, rows, truth.actions[:, :span], history, batch_size)
        metrics[wm.name] = horizon_metrics(truth.steps_to_failure, truth.steps_run, pred, k, span)
        result["models"][wm.name] = {"path": str(wm.path) if wm.path else None, **metrics[wm.name],
                                     "pred_steps": pred.tolist()}
        per_model[wm.name] = {"true": truth.steps_to_failure, "pred": pred, "span": span, "frame_skip": k}
    _plot(per_model, out / "horizon_scatter.png", f"time to failure under '{actions}' ({len(rows)} starts)")
    where = f" with {spec.safety.quantity} in {list(quantity_range)}" if quantity_range else ""
    crossing = int((truth.steps_to_failure >= 1).sum())
    md = [(f"## Prediction horizon\n\nDataset {frames.root}, env {spec.name}, {len(chosen)} episodes ({source}); "
          f"{len(rows)} safe starts{where}, {history} filtered world-model steps, actions '{actions}', up to "
          f"{env_horizon} env steps; {crossing} starts cross {spec.safety.quantity} > {spec.safety.threshold}.\n"),
          horizon_markdown(metrics, "Imagined vs true env steps to failure")]
    write_json(result, out / "horizon.json")
    (out / "horizon.md").write_text("\n".join(md))
    return result
