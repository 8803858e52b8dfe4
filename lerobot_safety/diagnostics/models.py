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
from lerobot_safety.world_models.base import STATE_MODALITY, subsample_actions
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
    """Model observations ``{m: [*rows.shape, ...]}`` of ``rows`` and the world-model actions ``[*rows.shape, A]``
    of the steps that start at them (:func:`wm_actions`)."""
    device = wm.device
    batch: dict[str, torch.Tensor] = {}
    for m in wm.model.input_modalities:
        if m == STATE_MODALITY:
            batch[STATE_KEY] = torch.from_numpy(frames.state[rows]).to(device)
        else:
            img = torch.from_numpy(frames.images[m][rows]).to(device)
            batch[image_key(m)] = img.movedim(-1, -3).float().div_(255.0)
    batch[ACTION_KEY] = wm_actions(wm, frames, rows, normalize=False)
    if wm.preprocessor is not None:
        batch = wm.preprocessor(batch)
    obs = {m: x.to(device) for m, x in wm.model.observations(batch).items()}
    return obs, batch[ACTION_KEY].to(device=device, dtype=torch.float32)


def wm_actions(wm: WorldModel, frames: SafetyFrames, rows: np.ndarray, normalize: bool = True) -> torch.Tensor:
    """The actions ``[..., n, A]`` of the world-model steps that start at the frames ``rows [..., n]`` (each row of
    ``rows`` a window of one episode, ``frame_skip`` apart): the ``frame_skip`` env actions from each frame,
    reduced by :func:`~lerobot_safety.world_models.base.subsample_actions` (the one env -> world-model action
    rule). Env actions past the end of the episode (the last frame's step, which no window imagines) repeat its
    last one. ``normalize``: through the model's preprocessor (model units), else in dataset units."""
    k = int(wm.model.frame_skip)
    rows = np.asarray(rows, dtype=np.int64)
    flat = rows.reshape(-1, rows.shape[-1])  # [W, n]
    ends = np.zeros(int(frames.episode_index.max()) + 1, dtype=np.int64)
    for e, (_, b) in frames.episode_slices().items():
        ends[e] = b
    last = ends[frames.episode_index[flat[:, -1]]] - 1  # [W]: the last frame of each window's episode
    env_rows = np.minimum(flat[..., None] + np.arange(k), last[:, None, None])  # [W, n, k]
    env = torch.from_numpy(frames.action[env_rows.reshape(len(flat), -1)])  # [W, n k, A] consecutive env actions
    out = subsample_actions(env, k).to(wm.device)
    if out.shape[:2] != flat.shape:
        raise ValueError(f"expected {flat.shape[1]} world-model actions per window, got {out.shape[1]}")
    out = out.reshape(*rows.shape, out.shape[-1])
    if not normalize:
        return out
    return to_model_actions(wm, out, None if frames.state is None else frames.state[rows])


def to_model_actions(wm: WorldModel, actions: torch.Tensor, state: np.ndarray | None = None) -> torch.Tensor:
    """Env-unit ``actions [..., A]`` in the model's units (its preprocessor; ``state [..., S]`` rides along, as
    LeRobot's processor pipeline needs an observation in the batch)."""
    batch = {ACTION_KEY: torch.as_tensor(actions).to(wm.device)}
    if state is not None:
        batch[STATE_KEY] = torch.as_tensor(state).to(wm.device)
    if wm.preprocessor is not None:
        batch = wm.preprocessor(batch)
    return batch[ACTION_KEY].to(device=wm.device, dtype=torch.float32)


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


