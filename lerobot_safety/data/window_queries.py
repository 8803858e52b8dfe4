"""One Arrow query per delta-timestamp window instead of one per key.

LeRobot 0.6's ``DatasetReader._query_hf_dataset`` fetches every key of a training window with
``hf_dataset[key][indices]``. The dataset carries a custom formatting transform, and for such datasets
``datasets`` (4.x) formats *every* column for each of those per-key queries: a window of 16 frames with
six observation/action keys and two image columns decodes 6 x 16 x 2 = 192 PNGs where 32 are needed.
On a CPU that makes world-model training data-bound (about 40 ms per window at 32 px, idle).

:func:`install` replaces that method with one that groups the keys whose query indices are identical
(for our world models: all of them) and fetches each group's rows once. The tensors it returns are
exactly those of the original (tested against it); the cost is never higher, because the original
already formats whole rows per key. It is installed when the plugin package is imported (so
``lerobot-train`` benefits) and can be turned off with ``LEROBOT_SAFETY_GROUPED_QUERIES=0``.

Overlapping windows read each frame several times (a 16-frame window per sample: every frame about 16 times
per pass over the data), and decoding a PNG into a float tensor is most of a window's cost. So the decoded
frames of image columns, and the formatted rows of the other columns, are also kept per reader (one per
data-loader worker), up to
``LEROBOT_SAFETY_FRAME_CACHE_MB`` (default :data:`DEFAULT_FRAME_CACHE_MB`; ``0`` turns it off; once full,
further frames are decoded each time). Frames come from the same formatting transform, fetched through a
view holding only the image columns, so the tensors are those of the original; the windows handed out are
stacked copies, never the cached tensors themselves.
"""

from __future__ import annotations

import os
from typing import Any

import torch

from lerobot_safety.data import lerobot_patches

ENV_SWITCH = "LEROBOT_SAFETY_GROUPED_QUERIES"
CACHE_SWITCH = "LEROBOT_SAFETY_FRAME_CACHE_MB"
DEFAULT_FRAME_CACHE_MB = 1024
_CACHE_ATTR = "_lerobot_safety_frame_cache"


def _nbytes(value: Any) -> int:
    """Bytes a cached value holds: a tensor's data, or a nominal 64 for anything else (ints, strings)."""
    return value.element_size() * value.nelement() if isinstance(value, torch.Tensor) else 64


class _FrameCache:
    """Decoded frames of one HF dataset's image columns, within a byte budget."""

    def __init__(self, hf_dataset: Any, image_columns: list[str], budget_bytes: int):
        self.hf_dataset = hf_dataset  # (identity: a reloaded dataset gets a new cache)
        self.image_columns = list(image_columns)
        self.images = hf_dataset.select_columns(image_columns)
        self.other_columns = [c for c in hf_dataset.column_names if c not in image_columns]
        self.others = hf_dataset.select_columns(self.other_columns) if self.other_columns else None
        self.frames: dict[tuple[str, int], torch.Tensor] = {}
        self.budget, self.used = budget_bytes, 0
        # The other columns' formatted rows (states, actions, labels, indices), kept like the frames: formatting
        # a few small columns through the transform costs as much per row as a cached frame saves.
        self.other_rows: dict[int, dict[str, Any]] = {}
        self.other_used = 0

    def _fits(self, size: int) -> bool:
        """Whether ``size`` more bytes fit the budget that the frames and the rows share."""
        return self.used + self.other_used + size <= self.budget

    def _others(self, relative: list[int]) -> dict[str, list]:
        missing = sorted({i for i in relative if i not in self.other_rows})
        fetched = self.others[missing] if missing else {}
        decoded = {i: {k: column[j] for k, column in fetched.items()} for j, i in enumerate(missing)}
        for i, row in decoded.items():
            size = sum(_nbytes(v) for v in row.values())
            if self._fits(size):
                self.other_rows[i] = row
                self.other_used += size
        picked = [self.other_rows[i] if i in self.other_rows else decoded[i] for i in relative]
        return {k: [row[k] for row in picked] for k in self.other_columns}

    def rows(self, relative: list[int], keys: list[str]) -> dict[str, list[torch.Tensor]]:
        image_keys = [k for k in keys if k in self.image_columns]
        rows: dict[str, list] = {}
        other_keys = [k for k in keys if k not in image_keys]
        if image_keys:  # frames first: within a tight budget they save the most
            missing = sorted({i for i in relative for k in image_keys if (k, i) not in self.frames})
            fetched = self.images[missing] if missing else {}
            decoded = {(k, i): fetched[k][j] for k in image_keys for j, i in enumerate(missing)}
            for (k, i), frame in decoded.items():
                size = _nbytes(frame)
                if (k, i) not in self.frames and self._fits(size):
                    self.frames[(k, i)] = frame
                    self.used += size
            for k in image_keys:
                rows[k] = [self.frames[(k, i)] if (k, i) in self.frames else decoded[(k, i)] for i in relative]
        if other_keys:
            rows.update(self._others(relative))
        return rows


def _frame_cache(reader: Any) -> _FrameCache | None:
    value = os.environ.get(CACHE_SWITCH, str(DEFAULT_FRAME_CACHE_MB))
    try:
        budget_mb = float(value)
    except ValueError:
        raise ValueError(f"{CACHE_SWITCH} must be a number of MiB (0: no frame cache), got {value!r}") from None
    image_columns = [k for k in reader._meta.image_keys if k in reader.hf_dataset.column_names]
    if budget_mb <= 0 or not image_columns:
        return None
    cache = reader.__dict__.get(_CACHE_ATTR)
    if cache is None or cache.hf_dataset is not reader.hf_dataset:
        cache = _FrameCache(reader.hf_dataset, image_columns, int(budget_mb * 2**20))
        setattr(reader, _CACHE_ATTR, cache)
    return cache


def grouped_query_hf_dataset(self: Any, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
    """Drop-in for ``DatasetReader._query_hf_dataset``: same result, one row fetch per distinct index list."""
    groups: dict[tuple[int, ...], list[str]] = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        relative = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        groups.setdefault(tuple(relative), []).append(key)
    cache = _frame_cache(self) if groups else None
    result: dict[str, torch.Tensor] = {}
    for relative, keys in groups.items():
        rows = self.hf_dataset[list(relative)] if cache is None else cache.rows(list(relative), keys)
        for key in keys:
            result[key] = torch.stack(rows[key])
    return result


def install() -> bool:
    """Patch LeRobot's dataset reader (idempotent). Returns whether the grouped query is active."""
    return lerobot_patches.install("lerobot.datasets.dataset_reader", "DatasetReader", "_query_hf_dataset",
                                   grouped_query_hf_dataset, ENV_SWITCH)


def uninstall() -> None:
    """Restore LeRobot's original method (used by the equivalence test)."""
    lerobot_patches.uninstall("lerobot.datasets.dataset_reader", "DatasetReader", "_query_hf_dataset")
