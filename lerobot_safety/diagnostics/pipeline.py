"""World-model-facing diagnostics: the ``diagnose observability`` and ``diagnose rollout`` pipelines.

Both pipelines read a LeRobot v3 safety dataset with the stock :class:`LeRobotDataset` (columns of its
``hf_dataset``, images decoded in batches), restrict it to trajectories the world model never saw, and
write JSON + a Markdown table + PNG plots to an output folder.

* :func:`diagnose_observability` -- per image modality (and their concatenation) an embedding of every
  frame, either the world model's encoder branch of that modality (``Enc_m(o^m_t)``, the CNN + MLP the
  RSSM feeds into its posterior) or, without a world model, the raw signal (area-downsampled pixels);
  then :func:`~lerobot_safety.diagnostics.stats.observability_probe` per modality with the trajectory as
  group. One row per modality: normalised MI, MI bits, accuracy, balanced accuracy, n.
* :func:`diagnose_rollout` -- windows of ``history + horizon`` frames of held-out trajectories; the
  first ``history`` frames are filtered (posterior mean), the RSSM imagines ``horizon`` steps open loop
  under the recorded actions, and every imagined step is classified unsafe iff ``l(f) < 0``; compared
  with the recorded labels via :func:`~lerobot_safety.diagnostics.stats.safety_confusion`. With two
  world models also the tables restricted to the (window, step) samples where their predictions
  disagree. Latent-state check: classification of the posterior after ``latent_history`` filtered steps.
  Strips of real vs imagined (decoded) frames with true and predicted labels.

Units: images are fed to the RSSM in ``[0, 1]`` (the model normalises each modality itself);
``action`` (and ``observation.state`` when the model uses it) go through the checkpoint's LeRobot
preprocessor (mean/std of the training data), exactly as in training.

Action convention (see :mod:`lerobot_safety.world_models.rssm`): the window ``s .. s+history+horizon-1``
is filtered on frames ``s .. s+history-1`` from the zero state (as in training, whose windows also start
from the zero state); imagination from the posterior at ``t = s+history-1`` under
``a_t, ..., a_{t+horizon-1}`` yields the priors at ``t+1 .. t+horizon``, compared with the labels of
those frames.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm.auto import tqdm

from lerobot_safety.data.schema import (
    ACTION_KEY,
    FAILURE_KEY,
    MODALITIES,
    STATE_KEY,
    check_safety_dataset_features,
    image_key,
    recorded_modalities,
)
from lerobot_safety.data.splits import load_splits
from lerobot_safety.diagnostics.plots import plot_frame_strips
from lerobot_safety.diagnostics.stats import SafetyConfusion, observability_probe, safety_confusion
from lerobot_safety.world_models.base import STATE_MODALITY
from lerobot_safety.world_models.loading import LoadedWorldModel

logger = logging.getLogger(__name__)

__all__ = [
    "SafetyFrames",
    "WorldModel",
    "confusion_markdown",
    "diagnose_observability",
    "diagnose_rollout",
    "disagreement_confusions",
    "encoder_embeddings",
    "filter_and_imagine",
    "latent_state_predictions",
    "load_safety_frames",
    "load_world_model",
    "make_windows",
    "observability_markdown",
    "observability_table",
    "raw_signal_embeddings",
    "resolve_episodes",
]


# ==================================================================================================
# dataset reading
# ==================================================================================================
@dataclass
class SafetyFrames:
    """Frames of (a subset of the episodes of) a safety dataset, sorted by ``(episode, frame)``.

    Attributes:
        episode_index, frame_index: ``[N]`` int64.
        unsafe: ``[N]`` bool, ``observation.failure > 0.5``.
        action: ``[N, A]`` float32 (env units, as recorded).
        state: ``[N, S]`` float32 or ``None``.
        images: modality -> ``[N, H, W, 3]`` uint8.
        root: dataset folder.
    """

    episode_index: np.ndarray
    frame_index: np.ndarray
    unsafe: np.ndarray
    action: np.ndarray
    state: np.ndarray | None
    images: dict[str, np.ndarray]
    root: Path | None = None

    def __len__(self) -> int:
        return int(self.episode_index.shape[0])

    @property
    def episodes(self) -> list[int]:
        return [int(e) for e in np.unique(self.episode_index)]

    def episode_slices(self) -> dict[int, tuple[int, int]]:
        """episode -> ``(first_row, end_row)`` (rows of an episode are contiguous)."""
        eps, starts, counts = np.unique(self.episode_index, return_index=True, return_counts=True)
        return {int(e): (int(s), int(s + c)) for e, s, c in zip(eps, starts, counts, strict=True)}


def _open_dataset(dataset: Any, repo_id: str | None):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if isinstance(dataset, LeRobotDataset):
        return dataset
    root = Path(dataset)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset folder (no meta/info.json)")
    return LeRobotDataset(repo_id or f"local/{root.name}", root=root)


def load_safety_frames(
    dataset: Any,
    *,
    repo_id: str | None = None,
    episodes: Sequence[int] | None = None,
    modalities: Sequence[str] | None = None,
    batch_size: int = 2048,
    progress: bool = True,
) -> SafetyFrames:
    """Read labels, actions, states and images of ``episodes`` (default: all) of a safety dataset.

    ``dataset`` is a dataset folder or a :class:`LeRobotDataset`. ``modalities`` (default: every
    recorded one) are decoded; a missing modality or a dataset without safety labels raises a clear
    ``ValueError`` (:func:`~lerobot_safety.data.schema.check_safety_dataset_features`).
    """
    ds = _open_dataset(dataset, repo_id)
    features = ds.meta.features
    check_safety_dataset_features(features, required_modalities=tuple(modalities or ()))
    mods = list(modalities) if modalities is not None else recorded_modalities(features)
    hf = ds.hf_dataset
    cols = hf.with_format("numpy", columns=["episode_index", "frame_index"])[:]
    ep_all = np.asarray(cols["episode_index"], dtype=np.int64).reshape(-1)
    if episodes is not None:
        wanted = np.unique(np.asarray(list(episodes), dtype=np.int64))
        unknown = np.setdiff1d(wanted, np.unique(ep_all))
        if unknown.size:
            raise ValueError(f"episodes {unknown.tolist()[:10]} are not in the dataset {ds.root} "
                             f"(it has episodes {int(ep_all.min())}..{int(ep_all.max())})")
        rows = np.flatnonzero(np.isin(ep_all, wanted))
    else:
        rows = np.arange(len(ep_all))
    if rows.size == 0:
        raise ValueError(f"no frames selected from {ds.root}")
    order = np.lexsort((np.asarray(cols["frame_index"])[rows], ep_all[rows]))
    rows = rows[order]
    sub = hf.select(rows.tolist())
    vec_keys = [FAILURE_KEY, ACTION_KEY, "episode_index", "frame_index"]
    vec_keys += [STATE_KEY] if STATE_KEY in features else []
    vec = sub.with_format("numpy", columns=vec_keys)[:]
    images: dict[str, np.ndarray] = {}
    for m in mods:
        key = image_key(m)
        if features[key]["dtype"] == "video":
            images[m] = _decode_video_frames(ds, rows, key, progress)
            continue
        fmt = sub.with_format("numpy", columns=[key])
        chunks = []
        for start in tqdm(range(0, len(rows), batch_size), desc=f"decoding {m}", unit="batch",
                          disable=not progress, leave=False):
            chunks.append(np.asarray(fmt[start : start + batch_size][key]))
        arr = np.concatenate(chunks).astype(np.uint8, copy=False)
        if arr.ndim != 4 or arr.shape[-1] != 3:
            raise ValueError(f"{key} decoded to shape {arr.shape}; expected [N, H, W, 3]")
        images[m] = arr
    return SafetyFrames(
        episode_index=np.asarray(vec["episode_index"], dtype=np.int64).reshape(-1),
        frame_index=np.asarray(vec["frame_index"], dtype=np.int64).reshape(-1),
        unsafe=np.asarray(vec[FAILURE_KEY], dtype=np.float32).reshape(-1) > 0.5,
        action=np.asarray(vec[ACTION_KEY], dtype=np.float32).reshape(len(rows), -1),
        state=np.asarray(vec[STATE_KEY], dtype=np.float32).reshape(len(rows), -1) if STATE_KEY in vec else None,
        images=images,
        root=Path(ds.root),
    )


def _decode_video_frames(ds: Any, rows: np.ndarray, key: str, progress: bool) -> np.ndarray:
    """Video-backed modality: decode through dataset items (slower than image columns)."""
    out = []
    for r in tqdm(rows.tolist(), desc=f"decoding {key}", unit="frame", disable=not progress, leave=False):
        img = ds[int(r)][key]  # [C, H, W] float in [0, 1]
        out.append((img.permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy())
    return np.stack(out)


def resolve_episodes(
    available: Sequence[int],
    *,
    episodes: Sequence[int] | None = None,
    splits_file: str | Path | None = None,
    split: str = "test",
    held_out: Sequence[Sequence[int] | None] = (),
    require_held_out: bool = False,
) -> tuple[list[int], str]:
    """Episodes to diagnose and a description of where they come from.

    Priority: explicit ``episodes``; the ``split`` of a splits JSON (:func:`load_splits`); the
    intersection of the world models' held-out episodes (``held_out``, one entry per model, ``None``
    when a model stores none); else, unless ``require_held_out``, every available episode.
    """
    avail = sorted({int(e) for e in available})
    if episodes is not None:
        chosen, source = sorted({int(e) for e in episodes}), "--episodes"
    elif splits_file is not None:
        splits = load_splits(splits_file)
        if split not in splits:
            raise ValueError(f"{splits_file} has no split {split!r}; it has {sorted(splits)}")
        chosen, source = sorted(splits[split]), f"split {split!r} of {splits_file}"
    elif held_out:
        if any(h is None or len(h) == 0 for h in held_out):
            raise ValueError(
                "a world model stores no held-out (validation) episodes: pass the trajectories it never saw "
                "with --episodes or --splits"
            )
        common = set(int(e) for e in held_out[0])
        for h in held_out[1:]:
            common &= {int(e) for e in h}
        if not common:
            raise ValueError("the world models share no held-out episode: pass common unseen episodes with --episodes")
        chosen, source = sorted(common), "held-out episodes of the world model(s)"
    elif require_held_out:
        raise ValueError("no held-out episodes: pass --episodes or --splits")
    else:
        chosen, source = avail, "all episodes (no world model)"
    missing = sorted(set(chosen) - set(avail))
    if missing:
        raise ValueError(f"episodes {missing[:10]} ({source}) are not in the dataset (it has {len(avail)} episodes)")
    if not chosen:
        raise ValueError(f"no episodes selected ({source})")
    return chosen, source


# ==================================================================================================
# world models
# ==================================================================================================
WorldModel = LoadedWorldModel
"""The diagnostics' world model: :class:`lerobot_safety.world_models.loading.LoadedWorldModel`."""


def check_frames(wm: WorldModel, frames: SafetyFrames) -> None:
    """Raise ``ValueError`` if the frames lack a modality the model reads or have other image sizes."""
    for m in wm.model.input_modalities:
        if m == STATE_MODALITY:
            if frames.state is None:
                raise ValueError(f"world model {wm.name!r} reads observation.state, which the dataset lacks")
            continue
        if m not in frames.images:
            raise ValueError(
                f"world model {wm.name!r} reads the image modality {m!r}, which the dataset lacks "
                f"(it records {sorted(frames.images)})"
            )
        want = tuple(wm.model.modality_shapes[m])
        h, w, c = frames.images[m].shape[1:]
        if (c, h, w) != want:
            raise ValueError(f"world model {wm.name!r} expects {m} images of shape {want} (C, H, W); "
                             f"the dataset has {(c, h, w)}")


def model_inputs(wm: WorldModel, frames: SafetyFrames, rows: np.ndarray) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Model observations ``{m: [*rows.shape, ...]}`` and actions ``[*rows.shape, A]`` of ``rows``."""
    device = wm.device
    batch: dict[str, torch.Tensor] = {}
    for m in wm.model.input_modalities:
        if m == STATE_MODALITY:
            batch[STATE_KEY] = torch.from_numpy(frames.state[rows]).to(device)
        else:
            img = torch.from_numpy(frames.images[m][rows]).to(device)
            batch[image_key(m)] = img.movedim(-1, -3).float().div_(255.0)
    batch[ACTION_KEY] = torch.from_numpy(frames.action[rows]).to(device)
    if wm.preprocessor is not None:
        batch = wm.preprocessor(batch)
    obs = {m: x.to(device) for m, x in wm.model.observations(batch).items()}
    return obs, batch[ACTION_KEY].to(device=device, dtype=torch.float32)


def load_world_model(path: str | Path, device: str | torch.device = "cpu", name: str | None = None) -> WorldModel:
    """Load a world-model checkpoint with its preprocessor (the one strict loader,
    :func:`lerobot_safety.world_models.loading.load_world_model`)."""
    from lerobot_safety.world_models.loading import load_world_model as _load

    return _load(path, device, name)


def _as_world_model(wm: WorldModel | str | Path, device: str | torch.device) -> WorldModel:
    if isinstance(wm, WorldModel):
        return wm.eval()
    return load_world_model(wm, device=device)


def _unique_names(models: Sequence[WorldModel]) -> None:
    seen: dict[str, int] = {}
    for wm in models:
        if wm.name in seen:
            seen[wm.name] += 1
            wm.name = f"{wm.name}_{seen[wm.name]}"
        else:
            seen[wm.name] = 0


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
                               "n_trajectories": int(len(np.unique(groups))),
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


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.{digits}f}"
    return str(x)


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


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), constrained_layout=True)
    FigureCanvasAgg(fig)
    return fig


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
    fig = _new_figure(max(6.0, 1.4 * len(labels) + 3.0), 4.2)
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


def _json_default(x: Any) -> Any:
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def _write_json(obj: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # NaN (e.g. an undefined F1) is written as null so that the file is strict JSON
    path.write_text(json.dumps(_nan_to_none(obj), indent=2, default=_json_default) + "\n")
    return path


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, Mapping):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    return obj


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
) -> dict[str, Any]:
    """Observability table of a world model's encoder branches (or of the raw signals).

    With ``world_model`` (a :class:`WorldModel` or a checkpoint path): embeddings of each image modality
    the model reads and of their concatenation, on its held-out trajectories (or ``episodes`` /
    ``splits_file``). Without: raw-signal embeddings (:func:`raw_signal_embeddings` with ``raw_features``) of
    ``modalities`` (default: every recorded one) on all (or the selected) trajectories.

    Writes ``observability.json``, ``observability.md`` and ``observability.png`` to ``out_dir`` and
    returns the JSON content.
    """
    out = Path(out_dir)
    ds = _open_dataset(dataset, repo_id)
    wm = _as_world_model(world_model, device) if world_model is not None else None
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
        "raw_size": raw_size if wm is None else None,
        "raw_features": raw_features if wm is None else None,
        "l2": l2,
        "rows": rows,
    }
    title = f"Observability ({source_name}; {len(chosen)} trajectories, {len(frames)} frames)"
    _write_json(result, out / "observability.json")
    (out / "observability.md").write_text(
        observability_markdown(rows, title)
        + f"\nEpisodes: {source}. I/H(Y): Barber-Agakov lower bound of the normalised mutual information of a "
          f"temperature-scaled linear probe, 5-fold cross-fitting by trajectory (penalty and temperature chosen "
          f"inside the training folds), pooled over all trajectories, clipped at the label-prior baseline 0 "
          f"(* in the CI column: clipped); 95% CI: cluster bootstrap over trajectories; over seeds {list(seeds)} of "
          f"the fold assignment (seeds with single-class training folds are skipped, see the JSON).\n"
    )
    _plot_observability({source_name: rows}, out / "observability.png", title)
    return result


# ==================================================================================================
# rollout
# ==================================================================================================
def make_windows(
    frames: SafetyFrames, length: int, stride: int = 1, episodes: Sequence[int] | None = None
) -> np.ndarray:
    """Row indices ``[W, length]`` of every window of ``length`` consecutive frames inside one episode,
    starting at frames ``0, stride, 2 stride, ...`` of each episode (windows never cross episodes)."""
    if length < 1 or stride < 1:
        raise ValueError(f"window length and stride must be >= 1; got {length}, {stride}")
    slices = frames.episode_slices()
    keep = set(slices) if episodes is None else {int(e) for e in episodes}
    wins = [np.arange(s, s + length) for e, (a, b) in slices.items() if e in keep
            for s in range(a, b - length + 1, stride)]
    return np.stack(wins) if wins else np.empty((0, length), dtype=np.int64)


@torch.no_grad()
def filter_and_imagine(
    wm: WorldModel, frames: SafetyFrames, windows: np.ndarray, history: int, horizon: int,
    batch_size: int = 256, progress: bool = True, keep_features: np.ndarray | None = None,
) -> dict[str, Any]:
    """Open-loop predictions on ``windows`` ``[W, history + horizon]`` (batched over windows).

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
        act_all = _actions(wm, frames, rows[:, history - 1 : history - 1 + horizon])  # a_t .. a_{t+H-1}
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


def _actions(wm: WorldModel, frames: SafetyFrames, rows: np.ndarray) -> torch.Tensor:
    """Model-unit actions of ``rows`` (through the preprocessor, without decoding images twice)."""
    batch = {ACTION_KEY: torch.from_numpy(frames.action[rows]).to(wm.device)}
    if frames.state is not None:  # LeRobot's processor pipeline needs an observation in the batch
        batch[STATE_KEY] = torch.from_numpy(frames.state[rows]).to(wm.device)
    if wm.preprocessor is not None:
        batch = wm.preprocessor(batch)
    return batch[ACTION_KEY].to(device=wm.device, dtype=torch.float32)


@torch.no_grad()
def latent_state_predictions(wm: WorldModel, frames: SafetyFrames, windows: np.ndarray, batch_size: int = 256,
                             progress: bool = True) -> dict[str, np.ndarray]:
    """Latent-state check: filter each window ``[W, L]`` (posterior mean from the zero state) and classify
    the posterior after its ``L``-th frame (unsafe iff ``l(f) < 0``) against the label of that frame."""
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
        lines.append("| " + " | ".join([name] + [_fmt(d[k]) for k in _CONF_COLS]) + " |")
    return "\n".join(lines) + "\n"


def _to_uint8_frames(x: torch.Tensor) -> np.ndarray:
    """``[T, C, H, W]`` in [0, 1] -> ``[T, H, W, 3]`` uint8 (grey images repeated to 3 channels)."""
    x = x.clamp(0.0, 1.0)
    if x.shape[1] == 1:
        x = x.repeat(1, 3, 1, 1)
    return (x[:, :3].movedim(1, -1) * 255.0).round().to(torch.uint8).numpy()


def _plot_per_step(per_step: Mapping[str, Sequence[Mapping[str, Any]]], path: Path, title: str) -> Path:
    fig = _new_figure(7.0, 4.2)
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

    Writes ``rollout.json``, ``rollout.md``, ``rollout_per_step.png`` and strips
    ``strip_<model>_<modality>_<k>.png`` to ``out_dir``; returns the JSON content. ``max_windows``
    subsamples the windows (with ``seed``) to bound the cost.
    """
    if not 1 <= len(world_models) <= 2:
        raise ValueError(f"diagnose rollout takes one or two world models; got {len(world_models)}")
    out = Path(out_dir)
    ds = _open_dataset(dataset, repo_id)
    check_safety_dataset_features(ds.meta.features)
    models = [_as_world_model(w, device) for w in world_models]
    _unique_names(models)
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
    windows = make_windows(frames, history + horizon, stride)
    if len(windows) == 0:
        raise ValueError(f"no episode of the {len(chosen)} selected ones has {history + horizon} frames "
                         f"(history {history} + horizon {horizon}); longest: "
                         f"{max(b - a for a, b in frames.episode_slices().values())}")
    n_all_windows = len(windows)
    windows = _subsample(windows, max_windows, seed)
    lat_windows = _subsample(make_windows(frames, latent_history, stride), max_windows, seed)
    truth = frames.unsafe[windows[:, history:]]
    strip_idx = _strip_windows(truth, n_strips, seed)

    result: dict[str, Any] = {
        "dataset": str(frames.root), "episodes": chosen, "episodes_source": source,
        "history": history, "horizon": horizon, "latent_history": latent_history, "stride": stride,
        "n_windows": int(len(windows)), "n_windows_available": int(n_all_windows),
        "unsafe_fraction": float(truth.mean()), "models": {}, "disagreement": None, "plots": [],
    }
    preds, per_step = {}, {}
    md = [f"## Open-loop safety classification\n\nDataset {frames.root}, {len(chosen)} episodes ({source}); "
          f"{len(windows)} windows of {history} filtered + {horizon} imagined steps (stride {stride}); "
          f"unsafe fraction of the imagined steps' labels {truth.mean():.3f}.\n"]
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
                        f"{wm.name}: real vs imagined {m}, episode {ep}, frames {fr}..{fr + horizon - 1} "
                        f"(after {history} filtered)",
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
    _write_json(result, out / "rollout.json")
    (out / "rollout.md").write_text("\n".join(md))
    return result
