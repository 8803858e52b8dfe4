"""Observability: raw-signal and world-model encoder embeddings, the probe table, its report and plot."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from lerobot_safety.data.schema import (
    check_safety_dataset_features,
    image_key,
    recorded_modalities,
)
from lerobot_safety.diagnostics.stats import observability_probe

logger = logging.getLogger(__name__)


from lerobot_safety.diagnostics.frames import SafetyFrames, load_safety_frames, open_dataset, resolve_episodes
from lerobot_safety.diagnostics.io import write_json
from lerobot_safety.diagnostics.models import WorldModel, as_world_model, check_frames
from lerobot_safety.diagnostics.plots import new_figure

# ==================================================================================================
# observability
# ==================================================================================================
RAW_FEATURES = ("pixels", "stats", "pixels+stats")


def intensity_statistics(images: np.ndarray, bins: int = 8, batch_size: int = 4096) -> np.ndarray:
    """Per-channel order statistics of ``[N, H, W, C]`` uint8 images, in ``[0, 1]`` units:
    max, mean, std, the 50/90/99 % quantiles and a ``bins``-bin intensity histogram (fractions of
    pixels), i.e. ``(6 + bins) * C`` features that do not depend on where in the image things are."""
    qs = torch.tensor([0.5, 0.9, 0.99])
    parts = []
    for start in range(0, len(images), batch_size):
        x = torch.from_numpy(images[start : start + batch_size]).flatten(1, 2).float().div_(255.0)  # [n, HW, C]
        q = torch.quantile(x, qs, dim=1).permute(1, 0, 2).flatten(1)
        idx = (x * bins).long().clamp_(max=bins - 1)  # [n, HW, C]
        hist = F.one_hot(idx, bins).float().mean(1).flatten(1)  # [n, C * bins]
        parts.append(torch.cat([x.amax(1), x.mean(1), x.std(1), q, hist], 1).numpy())
    return np.concatenate(parts).astype(np.float32)


def raw_signal_embeddings(
    frames: SafetyFrames, modalities: Sequence[str] | None = None, size: int = 8, features: str = "stats",
    grey_ir: bool = True, batch_size: int = 4096,
) -> dict[str, np.ndarray]:
    """Embeddings that need no world model, per modality plus their concatenation (``"rgb+ir"``).

    ``features``: ``"pixels"`` -- the frames area-downsampled to ``size x size`` (``[0, 1]``,
    flattened); ``"stats"`` -- :func:`intensity_statistics` (max, mean, std, quantiles, histogram per
    channel, the default); ``"pixels+stats"`` -- both. A linear probe cannot compute a maximum, so
    pixels alone hide a small bright object (e.g. the IR image of a hot vehicle) from it; the statistics
    make such position-independent signals linearly readable. (On Thermal Unicycle, adding the pooled
    pixels to the statistics only adds probe variance and lowers the bound.)

    ``grey_ir``: IR / grey images are stored with 3 identical channels; keep one.
    """
    if features not in RAW_FEATURES:
        raise ValueError(f"features must be one of {RAW_FEATURES}; got {features!r}")
    if size < 1:
        raise ValueError(f"size must be >= 1; got {size}")
    mods = list(modalities or frames.images)
    out: dict[str, np.ndarray] = {}
    for m in mods:
        if m not in frames.images:
            raise ValueError(f"the frames have no modality {m!r}; they have {sorted(frames.images)}")
        imgs = frames.images[m]
        if grey_ir and m == "ir":
            imgs = imgs[..., :1]
        blocks = []
        if "pixels" in features:
            parts = []
            for start in range(0, len(imgs), batch_size):
                x = torch.from_numpy(imgs[start : start + batch_size]).movedim(-1, 1).float().div_(255.0)
                parts.append(F.adaptive_avg_pool2d(x, (size, size)).flatten(1).numpy())
            blocks.append(np.concatenate(parts))
        if "stats" in features:
            blocks.append(intensity_statistics(imgs, batch_size=batch_size))
        out[m] = np.concatenate(blocks, axis=1).astype(np.float32)
    if len(mods) > 1:
        out["+".join(mods)] = np.concatenate([out[m] for m in mods], axis=1)
    return out


@torch.no_grad()
def encoder_embeddings(wm: WorldModel, frames: SafetyFrames, batch_size: int = 256,
                       progress: bool = True) -> dict[str, np.ndarray]:
    """Per image input modality the world model's encoder embedding (:meth:`LatentWorldModel.encode_modalities`;
    for the RSSM ``Enc_m(norm_m(o^m))``, the part of ``e_t`` that modality contributes), plus their
    concatenation when the model reads more than one image modality."""
    check_frames(wm, frames)
    wm.eval()
    mods = wm.image_inputs
    if not mods:
        raise ValueError(f"world model {wm.name!r} reads no image modality")
    out: dict[str, np.ndarray] = {}
    for m in mods:
        parts = []
        for start in tqdm(range(0, len(frames), batch_size), desc=f"encoding {m} ({wm.name})", unit="batch",
                          disable=not progress, leave=False):
            x = torch.from_numpy(frames.images[m][start : start + batch_size]).to(wm.device)
            parts.append(wm.model.encode_modalities({m: x.movedim(-1, 1).float().div_(255.0)})[m].float().cpu().numpy())
        out[m] = np.concatenate(parts)
    if len(mods) > 1:
        out["+".join(mods)] = np.concatenate([out[m] for m in mods], axis=1)
    return out


_PROBE_FIELDS = ("mi_normalized", "mi_bits", "label_entropy_bits", "accuracy", "balanced_accuracy",
                 "cross_entropy_bits")


def observability_table(
    embeddings: Mapping[str, np.ndarray], labels: np.ndarray, groups: np.ndarray, seeds: Sequence[int] = (0,),
    l2: float | Sequence[float] | None = None, refits: int | None = None,
) -> list[dict[str, Any]]:
    """One row per embedding: probe metrics averaged over ``seeds`` (each seed: one K-fold cross-fitting by
    trajectory, :func:`observability_probe`), their standard deviations (``*_std``) and medians
    (``*_median``), the per-seed results and ``n`` (samples). Seeds only move the fold assignment (every
    seed pools all trajectories), so one interval suffices: ``ci_low`` / ``ci_high`` are the 95 % interval
    of I/H(Y) of the first usable seed (``ci_seed``), the only seed that pays for the interval's refits;
    ``clipped``: the mean over seeds of the unclipped bound is below the label-prior baseline 0. ``l2``:
    candidate penalties (``None``: the probe's default grid, chosen by nested cross-validation); ``refits``:
    the first seed's refits (``None``: the probe's default).

    A seed whose training folds are degenerate (one class only) is skipped and listed in
    ``skipped_seeds``; if every seed fails, its error is raised.
    """
    rows = []
    kw = ({} if l2 is None else {"l2": l2}) | ({} if refits is None else {"refits": refits})
    for name, emb in embeddings.items():
        per_seed, skipped, last_err = [], [], None
        for seed in seeds:
            try:
                extra = {"refits": 0} if per_seed else {}  # one interval per row: the first seed's
                res = observability_probe(emb, labels, groups, seed=int(seed), **(kw | extra))
                per_seed.append({"seed": int(seed), **res.to_dict()})
            except ValueError as err:
                if "contain only" not in str(err):
                    raise
                skipped.append(int(seed))
                last_err = err
        if not per_seed:
            raise ValueError(f"observability probe of {name!r} failed for every seed: {last_err}")
        row: dict[str, Any] = {"modality": name, "dim": int(emb.shape[1]), "n": int(emb.shape[0]),
                               "n_trajectories": len(np.unique(groups)),
                               "unsafe_fraction": float(np.mean(labels))}
        for key in _PROBE_FIELDS:
            vals = np.array([r[key] for r in per_seed], dtype=np.float64)
            row[key] = float(vals.mean())
            row[f"{key}_std"] = float(vals.std(ddof=1)) if len(vals) > 1 else 0.0
            row[f"{key}_median"] = float(np.median(vals))
        first = per_seed[0]
        row["ci_low"], row["ci_high"], row["ci_seed"] = first["ci_low"], first["ci_high"], first["seed"]
        row["clipped"] = bool(np.mean([r["mi_normalized_raw"] for r in per_seed]) < 0.0)
        row["n_eval_mean"] = float(np.mean([r["n_eval"] for r in per_seed]))
        row["seeds"] = per_seed
        row["skipped_seeds"] = skipped
        rows.append(row)
    return rows


def observability_markdown(rows: Sequence[Mapping[str, Any]], title: str = "Observability") -> str:
    """Markdown table: modality, I/H(Y) (median over seeds), its 95 % interval (``*``: clipped at the
    label-prior baseline 0), I/H(Y) mean ± std over seeds, I bits, accuracy, balanced accuracy, n,
    trajectories, seeds."""
    def pm(row: Mapping[str, Any], key: str) -> str:
        std = row.get(f"{key}_std", 0.0)
        return f"{row[key]:.3f} ± {std:.3f}" if len(row.get("seeds", ())) > 1 else f"{row[key]:.3f}"

    lines = [f"### {title}", "",
             ("| modality | I/H(Y) median | I/H(Y) 95% CI | I/H(Y) mean ± std | I (bits) | accuracy | balanced accuracy "
              "| n | trajectories | seeds |"),
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        med = r.get("mi_normalized_median", r["mi_normalized"])
        ci = f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}]{'*' if r.get('clipped') else ''}" if "ci_low" in r else "-"
        lines.append(f"| {r['modality']} | {med:.3f} | {ci} | {pm(r, 'mi_normalized')} | {pm(r, 'mi_bits')} | "
                     f"{pm(r, 'accuracy')} | {pm(r, 'balanced_accuracy')} | {r['n']} | {r['n_trajectories']} | "
                     f"{len(r.get('seeds', ()))} |")
    return "\n".join(lines) + "\n"


def _plot_observability(tables: Mapping[str, Sequence[Mapping[str, Any]]], path: Path, title: str) -> Path:
    """Bars of the median over seeds of I/H(Y) and of the balanced accuracy per modality; error bars: the
    95 % bootstrap interval of I/H(Y), the interquartile range over seeds of the balanced accuracy."""
    labels, stats = [], {"mi_normalized": [], "balanced_accuracy": []}
    for source, rows in tables.items():
        for r in rows:
            labels.append(r["modality"] if len(tables) == 1 else f"{source}\n{r['modality']}")
            for key, acc in stats.items():
                vals = np.array([s[key] for s in r.get("seeds", ())] or [r[key]], dtype=np.float64)
                q25, med, q75 = np.percentile(vals, [25, 50, 75])
                if key == "mi_normalized" and "ci_low" in r:  # the bootstrap interval
                    q25, q75 = min(r["ci_low"], med), max(r["ci_high"], med)
                acc.append((med, med - q25, q75 - med))
    fig = new_figure(max(6.0, 1.4 * len(labels) + 3.0), 4.2)
    axes = fig.subplots(1, 2)
    xs = np.arange(len(labels))
    for ax, (key, vals), ylabel, ref in zip(axes, stats.items(), ("I(Y;X) / H(Y)", "balanced accuracy"), (0.0, 0.5)):
        med = np.array([v[0] for v in vals])
        err = np.array([[v[1] for v in vals], [v[2] for v in vals]])
        ax.bar(xs, med, yerr=err, capsize=5, color="tab:blue", alpha=0.85,
               label="median, 95% CI" if key == "mi_normalized" else "median, IQR over seeds")
        ax.set_xticks(xs, labels)
        ax.set_ylabel(ylabel)
        ax.set_ylim(min(0.0, float(np.min(med - err[0])) - 0.05), 1.05)
        ax.axhline(ref, color="black", linewidth=0.8, linestyle=":")
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)
    return path


def _every_kth_frame(frames: SafetyFrames, k: int) -> SafetyFrames:
    """The frames with ``frame_index % k == 0`` (every per-frame array of ``frames`` subsampled alike)."""
    keep = frames.frame_index % k == 0
    updates = {f.name: getattr(frames, f.name)[keep] for f in dataclasses.fields(frames)
               if isinstance(getattr(frames, f.name), np.ndarray)}
    return dataclasses.replace(frames, **updates, images={m: v[keep] for m, v in frames.images.items()})


def diagnose_observability(
    dataset: Any,
    out_dir: str | Path,
    world_model: WorldModel | str | Path | None = None,
    *,
    repo_id: str | None = None,
    episodes: Sequence[int] | None = None,
    splits_file: str | Path | None = None,
    split: str = "test",
    modalities: Sequence[str] | None = None,
    raw_size: int = 8,
    raw_features: str = "stats",
    seeds: Sequence[int] = tuple(range(10)),
    l2: float | Sequence[float] | None = None,
    device: str = "cpu",
    batch_size: int = 256,
    progress: bool = True,
    frame_stride: int = 1,
) -> dict[str, Any]:
    """Observability table of a world model's encoder branches (or of the raw signals).

    With ``world_model`` (a :class:`WorldModel` or a checkpoint path): embeddings of each image modality
    the model reads and of their concatenation, on its held-out trajectories (or ``episodes`` /
    ``splits_file``). Without: raw-signal embeddings (:func:`raw_signal_embeddings` with ``raw_features``) of
    ``modalities`` (default: every recorded one) on all (or the selected) trajectories.

    ``frame_stride = k`` keeps the frames with ``frame_index % k == 0`` of every trajectory: neighbouring frames
    are strongly correlated, so the probe's interval hardly widens while its cost drops about ``k``-fold.

    Writes ``observability.json``, ``observability.md`` and ``observability.png`` to ``out_dir`` and
    returns the JSON content.
    """
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1; got {frame_stride}")
    out = Path(out_dir)
    ds = open_dataset(dataset, repo_id)
    wm = as_world_model(world_model, device) if world_model is not None else None
    # with a world model, its own modality checks below give the more useful message
    check_safety_dataset_features(ds.meta.features, required_modalities=tuple(modalities or ()) if wm is None else ())
    available = sorted(int(e) for e in ds.meta.episodes["episode_index"])
    chosen, source = resolve_episodes(available, episodes=episodes, splits_file=splits_file, split=split,
                                      held_out=[wm.held_out_episodes] if wm is not None else ())
    if wm is not None:
        need = wm.image_inputs
        if modalities is not None:
            bad = [m for m in modalities if m not in need]
            if bad:
                raise ValueError(f"world model {wm.name!r} has no encoder for {bad}; it reads {need}")
            need = list(modalities)
        for m in need:
            if image_key(m) not in ds.meta.features:
                raise ValueError(f"world model {wm.name!r} reads {m!r}, which the dataset lacks "
                                 f"(it records {recorded_modalities(ds.meta.features)})")
        mods = need
        load_mods = wm.image_inputs
    else:
        mods = list(modalities) if modalities is not None else recorded_modalities(ds.meta.features)
        load_mods = mods
    frames = load_safety_frames(ds, episodes=chosen, modalities=load_mods, progress=progress)
    if frame_stride > 1:
        frames = _every_kth_frame(frames, frame_stride)
    if wm is not None:
        emb = encoder_embeddings(wm, frames, batch_size=batch_size, progress=progress)
        if modalities is not None:  # a subset of the model's modalities (their concatenation only if all)
            emb = {k: v for k, v in emb.items() if k in mods or k == "+".join(mods)}
        kind, source_name = "world_model_encoder", wm.name
    else:
        emb = raw_signal_embeddings(frames, mods, size=raw_size, features=raw_features)
        kind = "raw_signal"
        source_name = {"pixels": f"raw {raw_size}x{raw_size} pixels", "stats": "raw intensity statistics",
                       "pixels+stats": f"raw {raw_size}x{raw_size} pixels + intensity statistics"}[raw_features]
    rows = []
    for name in tqdm(list(emb), desc="observability probes", unit="modality", disable=not progress, leave=False):
        rows += observability_table({name: emb[name]}, frames.unsafe, frames.episode_index, seeds, l2=l2)
    result = {
        "kind": kind,
        "source": source_name,
        "world_model": str(wm.path) if wm is not None and wm.path is not None else None,
        "dataset": str(frames.root),
        "episodes": chosen,
        "episodes_source": source,
        "n_frames": len(frames),
        "unsafe_fraction": float(frames.unsafe.mean()),
        "seeds": [int(s) for s in seeds],
        "frame_stride": frame_stride,
        "raw_size": raw_size if wm is None else None,
        "raw_features": raw_features if wm is None else None,
        "l2": l2,
        "rows": rows,
    }
    every = f", 1 in {frame_stride} of each trajectory" if frame_stride > 1 else ""
    title = f"Observability ({source_name}; {len(chosen)} trajectories, {len(frames)} frames{every})"
    write_json(result, out / "observability.json")
    (out / "observability.md").write_text(
        observability_markdown(rows, title)
        + f"\nEpisodes: {source}. I/H(Y): Barber-Agakov lower bound of the normalised mutual information of a "
          f"temperature-scaled linear probe, 5-fold cross-fitting by trajectory (penalty and temperature chosen "
          f"inside the training folds), pooled over all trajectories, clipped to [0, 1] "
          f"(0: the label-prior baseline; * in the CI column: clipped); 95% CI: basic cluster bootstrap over "
          f"trajectories, widened for the probes' own refit variance; over seeds {list(seeds)} of "
          f"the fold assignment (seeds with single-class training folds are skipped, see the JSON).\n"
    )
    _plot_observability({source_name: rows}, out / "observability.png", title)
    return result


