"""Trajectory-level splits shared by training, diagnostics and calibration.

Every part of the product splits *by trajectory* (episode index), never by frame, with an explicit seed,
so that held-out / calibration trajectories never overlap the training ones.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np


def split_episodes(
    episode_indices: Iterable[int], fractions: Mapping[str, float], seed: int
) -> dict[str, list[int]]:
    """Partition ``episode_indices`` into named, disjoint, sorted groups.

    ``fractions`` maps split names to fractions summing to 1 (e.g. ``{"train": 0.8, "val": 0.1,
    "test": 0.1}``). Sizes are ``floor(f * n)`` with the remainder handed out in the given order, so
    every split with a positive fraction gets at least one episode when ``n >= len(fractions)``. The
    permutation depends only on ``seed`` and the sorted set of episode indices.
    """
    episodes = sorted({int(e) for e in episode_indices})
    names = list(fractions)
    values = np.asarray([float(fractions[k]) for k in names])
    if not names:
        raise ValueError("fractions must name at least one split")
    if np.any(values < 0) or not math.isclose(values.sum(), 1.0, abs_tol=1e-6):
        raise ValueError(f"split fractions must be non-negative and sum to 1, got {dict(fractions)}")
    n = len(episodes)
    positive = int((values > 0).sum())
    if n < positive:
        raise ValueError(f"cannot split {n} episodes into {positive} non-empty splits {names}")
    sizes = np.floor(values * n).astype(int)
    for i in range(n - sizes.sum()):  # hand out the remainder, first to empty positive splits
        empty = [j for j in range(len(names)) if values[j] > 0 and sizes[j] == 0]
        sizes[empty[0] if empty else i % len(names)] += 1
    order = np.random.default_rng(seed).permutation(n)
    out, start = {}, 0
    for name, size in zip(names, sizes, strict=True):
        out[name] = sorted(episodes[k] for k in order[start : start + size])
        start += size
    return out


def save_splits(splits: Mapping[str, list[int]], path: str | Path, **metadata) -> Path:
    """Write splits (plus e.g. ``seed`` / ``dataset`` metadata) as JSON, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps({"splits": {k: list(v) for k, v in splits.items()}, **metadata}, indent=2))
    tmp.replace(path)
    return path


def load_splits(path: str | Path) -> dict[str, list[int]]:
    return {k: list(v) for k, v in json.loads(Path(path).read_text())["splits"].items()}
