"""Open-loop and latent-state safety classification of world models on held-out trajectories."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from lerobot_safety.data.schema import (
    MODALITIES,
    check_safety_dataset_features,
    image_key,
    recorded_modalities,
)
from lerobot_safety.diagnostics.plots import plot_frame_strips
from lerobot_safety.diagnostics.stats import SafetyConfusion, safety_confusion

logger = logging.getLogger(__name__)


from lerobot_safety.diagnostics.frames import (
    SafetyFrames,
    load_safety_frames,
    open_dataset,
    resolve_episodes,
)
from lerobot_safety.diagnostics.io import fmt, write_json
from lerobot_safety.diagnostics.models import (
    WorldModel,
    as_world_model,
    check_frames,
    model_inputs,
    unique_names,
    wm_actions,
)
from lerobot_safety.diagnostics.plots import new_figure
from lerobot_safety.world_models.base import wm_frame_offsets


# ==================================================================================================
# rollout
# ==================================================================================================
def make_windows(
    frames: SafetyFrames, length: int, stride: int = 1, episodes: Sequence[int] | None = None, frame_skip: int = 1,
) -> np.ndarray:
    """Row indices ``[W, length]`` of every window of ``length`` world-model steps inside one episode: frames
    ``s, s + k, ..., s + (length - 1) k`` with ``k = frame_skip``
    (:func:`~lerobot_safety.world_models.base.wm_frame_offsets`, as the training windows), starting at
    frames ``0, stride, 2 stride, ...`` of each episode (``stride`` in env frames; windows never cross
    episodes)."""
    if length < 1 or stride < 1:
        raise ValueError(f"window length and stride must be >= 1; got {length}, {stride}")
    offsets = np.asarray(wm_frame_offsets(length, frame_skip), dtype=np.int64)
    slices = frames.episode_slices()
    keep = set(slices) if episodes is None else {int(e) for e in episodes}
    wins = [s + offsets for e, (a, b) in slices.items() if e in keep
            for s in range(a, b - int(offsets[-1]), stride)]
    return np.stack(wins) if wins else np.empty((0, length), dtype=np.int64)


def model_windows(wm: WorldModel, frames: SafetyFrames, length: int, stride: int = 1,
                  episodes: Sequence[int] | None = None) -> np.ndarray:
    """:func:`make_windows` on the world model's clock (its ``frame_skip``)."""
    return make_windows(frames, length, stride, episodes, frame_skip=int(wm.model.frame_skip))


@torch.no_grad()
def filter_and_imagine(
    wm: WorldModel, frames: SafetyFrames, windows: np.ndarray, history: int, horizon: int,
    batch_size: int = 256, progress: bool = True, keep_features: np.ndarray | None = None,
) -> dict[str, Any]:
    """Open-loop predictions on ``windows`` ``[W, history + horizon]`` (batched over windows).

    ``history`` and ``horizon`` count world-model steps: the windows' frames are ``frame_skip`` apart
    (:func:`model_windows`) and the actions are those of the world-model steps (:func:`wm_actions`).
    Returns ``margin`` / ``pred_unsafe`` / ``true_unsafe`` of the imagined steps ``[W, horizon]`` and,
    for the window indices in ``keep_features``, the imagined features ``features`` ``[K, horizon, F]``.
    """
    if windows.ndim != 2 or windows.shape[1] != history + horizon:
        raise ValueError(f"windows must be [W, history + horizon = {history + horizon}]; got {windows.shape}")
    if history < 1 or horizon < 1:
        raise ValueError(f"history and horizon must be >= 1; got {history}, {horizon}")
    check_frames(wm, frames)
    model = wm.eval().model
    margins, feats = [], []
    keep = np.zeros(len(windows), dtype=bool)
    if keep_features is not None:
        keep[np.asarray(keep_features, dtype=np.int64)] = True
    for start in tqdm(range(0, len(windows), batch_size), desc=f"open-loop rollouts ({wm.name})", unit="batch",
                      disable=not progress, leave=False):
        rows = windows[start : start + batch_size]
        obs, actions = model_inputs(wm, frames, rows[:, :history])
        act_all = wm_actions(wm, frames, rows[:, history - 1 : history - 1 + horizon])  # a_t .. a_{t+H-1}
        f = model.imagine(model.filter(obs, actions)[:, -1], act_all, sample=False)
        margins.append(model.margin(f).float().cpu())
        sel = np.flatnonzero(keep[start : start + len(rows)])
        if sel.size:
            feats.append(f[torch.from_numpy(sel).to(f.device)].float().cpu())
    margin = torch.cat(margins).numpy() if margins else np.empty((0, horizon), np.float32)
    truth = frames.unsafe[windows[:, history:]]
    out: dict[str, Any] = {"margin": margin, "pred_unsafe": margin < 0, "true_unsafe": truth}
    if keep.any():
        out["features"] = torch.cat(feats)
        out["feature_windows"] = np.flatnonzero(keep)
    return out


@torch.no_grad()
def latent_state_predictions(wm: WorldModel, frames: SafetyFrames, windows: np.ndarray, batch_size: int = 256,
                             progress: bool = True) -> dict[str, np.ndarray]:
    """Latent-state check: filter each window ``[W, L]`` (posterior mean from the zero state; ``L`` world-model
    steps, frames ``frame_skip`` apart, :func:`model_windows`) and classify the posterior after its ``L``-th
    frame (unsafe iff ``l(f) < 0``) against the label of that frame."""
    check_frames(wm, frames)
    model = wm.eval().model
    margins = []
    for start in tqdm(range(0, len(windows), batch_size), desc=f"latent-state check ({wm.name})", unit="batch",
                      disable=not progress, leave=False):
        rows = windows[start : start + batch_size]
        obs, actions = model_inputs(wm, frames, rows)
        margins.append(model.margin(model.filter(obs, actions)[:, -1]).float().cpu())
    margin = torch.cat(margins).numpy() if margins else np.empty((0,), np.float32)
    return {"margin": margin, "pred_unsafe": margin < 0, "true_unsafe": frames.unsafe[windows[:, -1]]}


def disagreement_confusions(
    preds: Mapping[str, Any], true_unsafe: Any
) -> tuple[np.ndarray, dict[str, SafetyConfusion | None]]:
    """Restrict to the samples where two models' predictions disagree.

    Args:
        preds: exactly two model names -> predicted unsafe flags (same shape as ``true_unsafe``).
        true_unsafe: true unsafe flags.

    Returns:
        ``(mask, tables)``: the boolean disagreement mask (shape of the inputs) and, per model, the
        :func:`safety_confusion` on the masked samples (``None`` when the models never disagree).
    """
    if len(preds) != 2:
        raise ValueError(f"the disagreement table needs exactly two models; got {len(preds)}")
    truth = np.asarray(true_unsafe).astype(bool)
    arrays = {}
    for k, v in preds.items():
        arr = np.asarray(v).astype(bool)
        if arr.shape != truth.shape:
            raise ValueError(f"predictions of {k!r} have shape {arr.shape}, labels {truth.shape}")
        arrays[k] = arr
    a, b = arrays.values()
    mask = a != b
    tables = {k: (safety_confusion(v[mask], truth[mask]) if mask.any() else None) for k, v in arrays.items()}
    return mask, tables


def _per_step(pred: np.ndarray, truth: np.ndarray) -> list[dict[str, Any]]:
    out = []
    for k in range(pred.shape[1]):
        c = safety_confusion(pred[:, k], truth[:, k])
        out.append({"step": k + 1, "accuracy": c.ts + c.tu, "f1": c.f1, "f1_unsafe": c.f1_unsafe,
                    "fs": c.fs, "fu": c.fu})
    return out


_CONF_COLS = ("ts", "fs", "fu", "tu", "f1", "f1_unsafe", "n")


def confusion_markdown(tables: Mapping[str, SafetyConfusion | Mapping[str, Any] | None], title: str) -> str:
    """Markdown table: one row per model with TS, FS, FU, TU, F1 (safe positive), F1 (unsafe positive), n."""
    lines = [f"### {title}", "", "| model | TS | FS | FU | TU | F1 (safe) | F1 (unsafe) | n |",
             "|---|---|---|---|---|---|---|---|"]
    for name, c in tables.items():
        if c is None:
            lines.append(f"| {name} | - | - | - | - | - | - | 0 |")
            continue
        d = c.to_dict() if isinstance(c, SafetyConfusion) else c
        lines.append("| " + " | ".join([name] + [fmt(d[k]) for k in _CONF_COLS]) + " |")
    return "\n".join(lines) + "\n"


def _to_uint8_frames(x: torch.Tensor) -> np.ndarray:
    """``[T, C, H, W]`` in [0, 1] -> ``[T, H, W, 3]`` uint8 (grey images repeated to 3 channels)."""
    x = x.clamp(0.0, 1.0)
    if x.shape[1] == 1:
        x = x.repeat(1, 3, 1, 1)
    return (x[:, :3].movedim(1, -1) * 255.0).round().to(torch.uint8).numpy()


def _plot_per_step(per_step: Mapping[str, Sequence[Mapping[str, Any]]], path: Path, title: str) -> Path:
    fig = new_figure(7.0, 4.2)
    ax = fig.add_subplot()
    for name, steps in per_step.items():
        ks = [s["step"] for s in steps]
        ax.plot(ks, [np.nan if s["f1"] is None else s["f1"] for s in steps], marker="o", label=f"{name}: F1 (safe)")
        ax.plot(ks, [s["accuracy"] for s in steps], linestyle="--", label=f"{name}: accuracy")
    ax.set_xlabel("imagined step")
    ax.set_ylabel("score")
    ax.set_ylim(0.0, 1.05)
    ax.set_title(title)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)
    return path


def _strip_windows(truth: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Up to ``n`` window indices for strips, preferring windows whose horizon holds both classes."""
    if n <= 0 or len(truth) == 0:
        return np.empty(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    mixed = np.flatnonzero(truth.any(1) & ~truth.all(1))
    unsafe = np.flatnonzero(truth.all(1))
    rest = np.setdiff1d(np.arange(len(truth)), np.concatenate([mixed, unsafe]))
    picks = []
    for pool in (mixed, unsafe, rest):
        pool = rng.permutation(pool)
        picks += pool[: n - len(picks)].tolist()
        if len(picks) >= n:
            break
    return np.sort(np.asarray(picks, dtype=np.int64))


def _subsample(windows: np.ndarray, max_windows: int | None, seed: int) -> np.ndarray:
    """At most ``max_windows`` rows of ``windows`` drawn without replacement (order kept)."""
    if max_windows is None or len(windows) <= max_windows:
        return windows
    return windows[np.sort(np.random.default_rng(seed).choice(len(windows), max_windows, replace=False))]


def diagnose_rollout(
    dataset: Any,
    world_models: Sequence[WorldModel | str | Path],
    out_dir: str | Path,
    *,
    history: int = 3,
    horizon: int = 16,
    latent_history: int = 5,
    stride: int = 1,
    max_windows: int | None = None,
    repo_id: str | None = None,
    episodes: Sequence[int] | None = None,
    splits_file: str | Path | None = None,
    split: str = "test",
    n_strips: int = 3,
    seed: int = 0,
    device: str = "cpu",
    batch_size: int = 256,
    progress: bool = True,
) -> dict[str, Any]:
    """Open-loop safety classification of one or two world models on held-out trajectories.

    ``history``, ``horizon`` and ``latent_history`` count world-model steps (``frame_skip`` env steps each;
    two models must share their ``frame_skip``, so that they are compared on the same windows); ``stride``
    is in env frames. Writes ``rollout.json``, ``rollout.md``, ``rollout_per_step.png`` and strips
    ``strip_<model>_<modality>_<k>.png`` to ``out_dir``; returns the JSON content. ``max_windows``
    subsamples the windows (with ``seed``) to bound the cost.
    """
    if not 1 <= len(world_models) <= 2:
        raise ValueError(f"diagnose rollout takes one or two world models; got {len(world_models)}")
    out = Path(out_dir)
    ds = open_dataset(dataset, repo_id)
    check_safety_dataset_features(ds.meta.features)
    models = [as_world_model(w, device) for w in world_models]
    unique_names(models)
    skips = {wm.name: int(wm.model.frame_skip) for wm in models}
    if len(set(skips.values())) != 1:
        raise ValueError(f"the world models run on different clocks (frame_skip {skips}); compare models of one "
                         "frame_skip, or diagnose each alone")
    frame_skip = next(iter(skips.values()))
    mods = sorted({m for wm in models for m in wm.image_inputs + wm.image_targets},
                  key=lambda m: MODALITIES.index(m) if m in MODALITIES else 99)
    for wm in models:
        for m in wm.image_inputs:
            if image_key(m) not in ds.meta.features:
                raise ValueError(f"world model {wm.name!r} reads {m!r}, which the dataset lacks "
                                 f"(it records {recorded_modalities(ds.meta.features)})")
    mods = [m for m in mods if image_key(m) in ds.meta.features]
    available = sorted(int(e) for e in ds.meta.episodes["episode_index"])
    chosen, source = resolve_episodes(available, episodes=episodes, splits_file=splits_file, split=split,
                                      held_out=[wm.held_out_episodes for wm in models])
    frames = load_safety_frames(ds, episodes=chosen, modalities=mods, progress=progress)
    windows = make_windows(frames, history + horizon, stride, frame_skip=frame_skip)
    if len(windows) == 0:
        raise ValueError(f"no episode of the {len(chosen)} selected ones has {history + horizon} world-model steps "
                         f"(history {history} + horizon {horizon}, frame_skip {frame_skip}: "
                         f"{(history + horizon - 1) * frame_skip + 1} frames); longest: "
                         f"{max(b - a for a, b in frames.episode_slices().values())}")
    n_all_windows = len(windows)
    windows = _subsample(windows, max_windows, seed)
    lat_windows = _subsample(make_windows(frames, latent_history, stride, frame_skip=frame_skip), max_windows, seed)
    truth = frames.unsafe[windows[:, history:]]
    strip_idx = _strip_windows(truth, n_strips, seed)

    result: dict[str, Any] = {
        "dataset": str(frames.root), "episodes": chosen, "episodes_source": source,
        "history": history, "horizon": horizon, "latent_history": latent_history, "stride": stride,
        "frame_skip": frame_skip,
        "n_windows": len(windows), "n_windows_available": int(n_all_windows),
        "unsafe_fraction": float(truth.mean()), "models": {}, "disagreement": None, "plots": [],
    }
    preds, per_step = {}, {}
    md = [(f"## Open-loop safety classification\n\nDataset {frames.root}, {len(chosen)} episodes ({source}); "
          f"{len(windows)} windows of {history} filtered + {horizon} imagined world-model steps (frame_skip "
          f"{frame_skip}, stride {stride}); "
          f"unsafe fraction of the imagined steps' labels {truth.mean():.3f}.\n")]
    open_tables, latent_tables = {}, {}
    for wm in models:
        roll = filter_and_imagine(wm, frames, windows, history, horizon, batch_size, progress, keep_features=strip_idx)
        conf = safety_confusion(roll["pred_unsafe"], roll["true_unsafe"])
        preds[wm.name] = roll["pred_unsafe"]
        per_step[wm.name] = _per_step(roll["pred_unsafe"], roll["true_unsafe"])
        entry: dict[str, Any] = {"path": str(wm.path) if wm.path else None,
                                 "input_modalities": list(wm.model.input_modalities),
                                 "open_loop": conf.to_dict(), "per_step": per_step[wm.name]}
        open_tables[wm.name] = conf
        if len(lat_windows):
            lat = latent_state_predictions(wm, frames, lat_windows, batch_size, progress)
            lconf = safety_confusion(lat["pred_unsafe"], lat["true_unsafe"])
            entry["latent_state"] = lconf.to_dict()
            latent_tables[wm.name] = lconf
        else:
            entry["latent_state"] = None
            latent_tables[wm.name] = None
        # strips of real vs imagined frames
        feats = roll.get("features")
        if feats is not None and len(strip_idx):
            for m in [t for t in wm.image_targets if t in frames.images]:
                with torch.no_grad():
                    decoded = wm.model.decode(feats.to(wm.device), targets=[m])[m].float().cpu()  # [K, H, C, h, w]
                for j, w_idx in enumerate(roll["feature_windows"].tolist()):
                    rows = windows[w_idx, history:]
                    ep, fr = int(frames.episode_index[rows[0]]), int(frames.frame_index[rows[0]])
                    path = plot_frame_strips(
                        frames.images[m][rows], _to_uint8_frames(decoded[j]), roll["true_unsafe"][w_idx],
                        roll["pred_unsafe"][w_idx], out / f"strip_{wm.name}_{m}_{j}.png",
                        f"{wm.name}: real vs imagined {m}, episode {ep}, frames {fr}..{fr + (horizon - 1) * frame_skip}"
                        + (f" every {frame_skip}" if frame_skip > 1 else "") + f" (after {history} filtered)",
                    )
                    result["plots"].append(path.name)
        result["models"][wm.name] = entry
    md.append(confusion_markdown(open_tables, f"Open loop: {history} observed, {horizon} imagined steps"))
    if len(models) == 2:
        mask, dtables = disagreement_confusions(preds, truth)
        result["disagreement"] = {"n": int(mask.sum()), "fraction": float(mask.mean()),
                                  "tables": {k: (v.to_dict() if v is not None else None) for k, v in dtables.items()}}
        md.append(confusion_markdown(dtables, f"Open loop, restricted to the {int(mask.sum())} samples "
                                              f"({mask.mean():.1%}) where the models disagree"))
    md.append(confusion_markdown(latent_tables, f"Latent-state check: posterior after {latent_history} filtered "
                                                f"steps ({len(lat_windows)} windows)"))
    md.append("TS: predicted safe, was safe; FS: predicted safe, was unsafe; FU: predicted unsafe, was safe; "
              "TU: predicted unsafe, was unsafe (fractions of all samples). F1 (safe): safe is the positive class.\n")
    _plot_per_step(per_step, out / "rollout_per_step.png", f"Open-loop classification per imagined step "
                                                           f"({history} filtered)")
    result["plots"].insert(0, "rollout_per_step.png")
    write_json(result, out / "rollout.json")
    (out / "rollout.md").write_text("\n".join(md))
    return result

