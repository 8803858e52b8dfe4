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
"""

from __future__ import annotations

import logging
import os
from typing import Any

import torch

logger = logging.getLogger(__name__)

_MARK = "_lerobot_safety_grouped"
ENV_SWITCH = "LEROBOT_SAFETY_GROUPED_QUERIES"


def grouped_query_hf_dataset(self: Any, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
    """Drop-in for ``DatasetReader._query_hf_dataset``: same result, one row fetch per distinct index list."""
    groups: dict[tuple[int, ...], list[str]] = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        relative = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        groups.setdefault(tuple(relative), []).append(key)
    result: dict[str, torch.Tensor] = {}
    for relative, keys in groups.items():
        rows = self.hf_dataset[list(relative)]
        for key in keys:
            result[key] = torch.stack(rows[key])
    return result


def install() -> bool:
    """Patch LeRobot's dataset reader (idempotent). Returns whether the grouped query is active."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return False
    try:
        from lerobot.datasets.dataset_reader import DatasetReader
    except ImportError:  # another LeRobot layout: leave it alone
        logger.debug("lerobot.datasets.dataset_reader not found; grouped window queries not installed")
        return False
    original = getattr(DatasetReader, "_query_hf_dataset", None)
    if original is None:
        return False
    if getattr(original, _MARK, False):
        return True
    grouped_query_hf_dataset.original = original  # type: ignore[attr-defined]
    setattr(grouped_query_hf_dataset, _MARK, True)
    DatasetReader._query_hf_dataset = grouped_query_hf_dataset
    return True


def uninstall() -> None:
    """Restore LeRobot's original method (used by the equivalence test)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    current = DatasetReader._query_hf_dataset
    if getattr(current, _MARK, False):
        DatasetReader._query_hf_dataset = current.original
