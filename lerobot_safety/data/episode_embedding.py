"""Embed a saved episode's images in one Arrow pass instead of one ``datasets.map`` call per frame.

LeRobot 0.6's ``DatasetWriter._save_episode_data`` turns the PNG files of an episode into bytes stored in
the parquet table with ``io_utils.embed_images``, which runs ``datasets.Dataset.map(embed_table_storage,
batched=False)``: one map call per frame, each rebuilding the Arrow schema and features, plus a dill
fingerprint of the map. At 32 px that bookkeeping, not the PNG reading, is most of the time a simulated
recording spends saving an episode.

:func:`embed_images_at_once` applies the same ``embed_table_storage`` to the episode's whole table at once.
The table it returns holds exactly the values of the original (same schema, same image bytes), so the
parquet files written from it hold the same tables; only the ``datasets`` fingerprint in their schema
metadata differs, which LeRobot's path draws at random anyway (``tests/data/test_episode_embedding.py``
compares every table with LeRobot's own path and fails loudly if LeRobot changes the function it replaces).
:func:`install` puts it in place of the name ``embed_images`` in ``lerobot.datasets.dataset_writer``; it is
installed when :mod:`lerobot_safety.data` is imported (our recorder and writer) and can be turned off with
``LEROBOT_SAFETY_EPISODE_EMBEDDING=0``. This module is the one place that knows how LeRobot embeds episode
images.
"""

from __future__ import annotations

import hashlib

from lerobot_safety.data import lerobot_patches

ENV_SWITCH = "LEROBOT_SAFETY_EPISODE_EMBEDDING"


def embed_images_at_once(dataset):
    """Drop-in for ``lerobot.datasets.io_utils.embed_images``: the same table, embedded in one pass."""
    import datasets
    from datasets.table import InMemoryTable, embed_table_storage

    if dataset._indices is not None:  # a selected / shuffled view: leave it to the original
        return embed_images_at_once.original(dataset)
    embedded = embed_table_storage(dataset.data.table)
    # A fingerprint derived from the input's, instead of one hashed from the whole table (dill-pickling every
    # image), which would cost as much as the embedding itself.
    fingerprint = hashlib.sha256(f"{dataset._fingerprint}:embedded".encode()).hexdigest()[:16]
    out = datasets.Dataset(InMemoryTable(embedded), info=dataset.info.copy(), split=dataset.split,
                           fingerprint=fingerprint)
    return out.with_format(**dataset.format)


def install() -> bool:
    """Patch LeRobot's episode writer (idempotent). Returns whether the one-pass embedding is active."""
    return lerobot_patches.install("lerobot.datasets.dataset_writer", None, "embed_images", embed_images_at_once,
                                   ENV_SWITCH)


def uninstall() -> None:
    """Restore LeRobot's original function (used by the equivalence test)."""
    lerobot_patches.uninstall("lerobot.datasets.dataset_writer", None, "embed_images")
