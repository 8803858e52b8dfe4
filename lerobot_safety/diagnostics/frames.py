"""Safety datasets read for diagnostics: frames, labels, episodes, and the episode selection rules."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from lerobot_safety.data.schema import (
    ACTION_KEY,
    ENV_STATE_KEY,
    FAILURE_KEY,
    STATE_KEY,
    check_safety_dataset_features,
    image_key,
    recorded_modalities,
)
from lerobot_safety.data.splits import load_splits

logger = logging.getLogger(__name__)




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
        env_state: ``[N, E]`` float32 privileged ``observation.environment_state`` (e.g. ``heat``), or ``None``.
    """

    episode_index: np.ndarray
    frame_index: np.ndarray
    unsafe: np.ndarray
    action: np.ndarray
    state: np.ndarray | None
    images: dict[str, np.ndarray]
    root: Path | None = None
    env_state: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.episode_index.shape[0])

    @property
    def episodes(self) -> list[int]:
        return [int(e) for e in np.unique(self.episode_index)]

    def episode_slices(self) -> dict[int, tuple[int, int]]:
        """episode -> ``(first_row, end_row)`` (rows of an episode are contiguous)."""
        eps, starts, counts = np.unique(self.episode_index, return_index=True, return_counts=True)
        return {int(e): (int(s), int(s + c)) for e, s, c in zip(eps, starts, counts, strict=True)}


def open_dataset(dataset: Any, repo_id: str | None):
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
    ds = open_dataset(dataset, repo_id)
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
    vec_keys += [ENV_STATE_KEY] if ENV_STATE_KEY in features else []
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
        env_state=(np.asarray(vec[ENV_STATE_KEY], dtype=np.float32).reshape(len(rows), -1)
                   if ENV_STATE_KEY in vec else None),
    )


def _decode_video_frames(ds: Any, rows: np.ndarray, key: str, progress: bool) -> np.ndarray:
    """Video-backed modality: decode through dataset items (slower than image columns)."""
    out = []
    for r in tqdm(rows.tolist(), desc=f"decoding {key}", unit="frame", disable=not progress, leave=False):
        img = ds[int(r)][key]  # [C, H, W] float in [0, 1]
        out.append((img.permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy())
    return np.stack(out)


def episode_ranges(episodes: Sequence[int]) -> str:
    """Sorted episode indices as runs, e.g. ``[0, 1, 2, 5, 7, 8] -> "0-2, 5, 7-8"``."""
    runs: list[list[int]] = []
    for e in sorted({int(e) for e in episodes}):
        if runs and e == runs[-1][1] + 1:
            runs[-1][1] = e
        else:
            runs.append([e, e])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs) or "none"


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
        chosen = sorted({int(e) for e in episodes})
        source = f"{len(chosen)} given episode{'s' if len(chosen) != 1 else ''} ({episode_ranges(chosen)})"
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
        common = {int(e) for e in held_out[0]}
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


