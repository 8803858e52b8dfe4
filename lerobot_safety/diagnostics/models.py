"""World models fed with dataset frames: the diagnostics' view of :class:`LoadedWorldModel`."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lerobot_safety.data.schema import (
    ACTION_KEY,
    STATE_KEY,
    image_key,
)
from lerobot_safety.world_models.base import STATE_MODALITY
from lerobot_safety.world_models.loading import LoadedWorldModel

logger = logging.getLogger(__name__)


from lerobot_safety.diagnostics.frames import SafetyFrames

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


def as_world_model(wm: WorldModel | str | Path, device: str | torch.device) -> WorldModel:
    if isinstance(wm, WorldModel):
        return wm.eval()
    return load_world_model(wm, device=device)


def unique_names(models: Sequence[WorldModel]) -> None:
    seen: dict[str, int] = {}
    for wm in models:
        if wm.name in seen:
            seen[wm.name] += 1
            wm.name = f"{wm.name}_{seen[wm.name]}"
        else:
            seen[wm.name] = 0


