"""The world-model protocol: the one interface the shields, the HJ filter, diagnostics and closed loop use.

A latent world model is seen as a batched, deterministic-by-default latent system with a safety head.
Everything is in the model's own units: observations as its LeRobot preprocessor leaves them (images in
``[0, 1]`` as ``[..., C, H, W]``, ``state`` standardised) and actions *normalised* the way it was trained.
A **latent** is a flat tensor ``[..., latent_dim]`` that is a complete state for imagination (for the RSSM
``concat(h, z)``; for a token model its flattened history), so consumers batch, repeat, index and store
latents like any tensor and never see a model's internal state type.

Action convention (the datasets'): frame ``t`` holds ``o_t`` and the action ``a_t`` applied *after* it.

=====================================  ===========================================================
``filter(obs, actions)``               latents after each observation ``[B, T, D]`` (``a_{t-1}`` enters step t)
``filter_step(latent, obs, prev)``     one online step; ``latent=None``: first step of an episode
``imagine(latent, actions)``           open loop from ``[B, D]`` under ``[B, H, A]`` -> ``[B, H, D]`` (times t+1..t+H)
``margin(latent)``                     failure margin ``l`` ``[...]``, unsafe iff ``l < 0``
``failure_probability(latent, tau)``   ``sigmoid(-l / tau)`` (what MPS thresholds)
``encode_modalities(obs)``             per input modality the encoder's embedding ``{m: [N, E_m]}`` (probes)
``decode(latent, targets)``            reconstructions ``{m: [..., C, H, W] in [0, 1]}`` (plots)
=====================================  ===========================================================

Modality names map to dataset keys with :func:`modality_key` (``"rgb" -> observation.images.rgb``,
``"state" -> observation.state``).

Frame skip: ``frame_skip = k`` env steps make one world-model step. The model's step from the observation at
env step ``t`` to the one at ``t + k`` takes the single action ``a_t``, the *first* env action executed after
``o_t`` (the training windows of the datasets sample frames and actions at the same offsets ``k * i``,
:func:`wm_frame_offsets`, so ``a_{t+1} .. a_{t+k-1}`` are never seen: the "every other action" convention
for ``k = 2``). The action is *subsampled*, not aggregated (e.g. the mean of the ``k`` actions), because

* it is the method's convention for the ViT world model (METHOD.md: "every other action -> 8-step WM
  rollout"), so every world model of the project has the same action semantics;
* it is causal at deployment: a shield decides at a world-model step with only ``a_t`` known (the nominal's
  later actions of the block are not proposed yet), and that one action is exactly the model's input. With
  a held action (the fallback, "stay", any zero-order-hold controller) subsampling and the mean coincide;
* its cost is explicit: on data with i.i.d. per-step actions (the Thermal Unicycle's uniformly random
  controls) the unseen ``k - 1`` actions act as process noise the model must average over.

Every conversion between env steps and world-model steps goes through :func:`is_wm_step`, :func:`wm_steps`,
:func:`wm_frame_offsets` and :func:`subsample_actions`. Quantities counted in steps of a world model
(imagination horizons, histories, the HJ discount ``gamma`` per step) are in world-model steps; an env-step
count is ``wm steps * frame_skip``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

__all__ = ["STATE_MODALITY", "LatentWorldModel", "check_frame_skip", "failure_probability", "is_wm_step",
           "modality_key", "subsample_actions", "wm_frame_offsets", "wm_steps"]

STATE_MODALITY = "state"
"""Name of the proprioceptive vector modality (``observation.state``)."""


def modality_key(modality: str) -> str:
    """Dataset key of a modality: ``"rgb" -> "observation.images.rgb"``, ``"state" -> "observation.state"``."""
    return "observation.state" if modality == STATE_MODALITY else f"observation.images.{modality}"


def failure_probability(margin: Tensor, temperature: float = 1.0) -> Tensor:
    """``p_fail = sigmoid(-l / tau)``: 0.5 on the margin's zero level set, monotone decreasing in ``l``."""
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return torch.sigmoid(-margin / temperature)


def check_frame_skip(frame_skip: int) -> int:
    """``frame_skip`` itself if it is an int >= 1, else ``ValueError``."""
    if isinstance(frame_skip, bool) or not isinstance(frame_skip, int) or frame_skip < 1:
        raise ValueError(f"frame_skip must be an int >= 1, got {frame_skip!r}")
    return frame_skip


def is_wm_step(env_steps_since: int, frame_skip: int) -> bool:
    """Whether an env step ``env_steps_since`` env steps after the last world-model step is a world-model step
    (``0``: the last one itself, e.g. the first step of an episode; then every ``frame_skip``-th)."""
    return env_steps_since % check_frame_skip(frame_skip) == 0


def wm_steps(env_steps: int, frame_skip: int, phase: int = 0) -> int:
    """World-model steps among ``env_steps`` consecutive env actions whose first is ``phase`` env steps after a
    world-model step: ``len(subsample_actions(...))``, ``ceil(env_steps / frame_skip)`` for ``phase = 0``."""
    k = check_frame_skip(frame_skip)
    first = (-phase) % k
    return max(0, -(-(env_steps - first) // k))


def wm_frame_offsets(n: int, frame_skip: int, start: int = 0) -> list[int]:
    """Env-frame offsets of ``n`` consecutive world-model steps from offset ``start``: ``start + k * i``.

    The delta indices of a training window (``observation_delta_indices = action_delta_indices``) and the
    frames a diagnostic window takes from an episode."""
    k = check_frame_skip(frame_skip)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return [start + k * i for i in range(n)]


def subsample_actions(actions: Tensor, frame_skip: int, horizon: int | None = None, phase: int = 0) -> Tensor:
    """The world-model actions of consecutive env actions ``actions [..., H, A]``: every ``frame_skip``-th one,
    those executed at world-model steps, at most ``horizon`` of them.

    ``phase``: env steps from the last world-model step to ``actions[..., 0, :]`` (``0 <= phase < frame_skip``);
    the first selected index is ``(-phase) % frame_skip``, so ``phase = 0`` gives ``actions[..., ::frame_skip, :]``.
    """
    k = check_frame_skip(frame_skip)
    if not 0 <= phase < k:
        raise ValueError(f"phase must lie in [0, frame_skip = {k}), got {phase}")
    out = actions[..., (-phase) % k :: k, :]
    return out if horizon is None else out[..., :horizon, :]


class LatentWorldModel(ABC):
    """See the module docstring. Implementations set the attributes below."""

    input_modalities: tuple[str, ...]
    reconstruction_targets: tuple[str, ...]
    # every modality it touches -> its shape ((C, H, W) for images, (D,) for ``state``)
    modality_shapes: Mapping[str, tuple[int, ...]]
    action_dim: int
    latent_dim: int
    frame_skip: int = 1

    @property
    def image_inputs(self) -> tuple[str, ...]:
        return tuple(m for m in self.input_modalities if m != STATE_MODALITY)

    @property
    def device(self) -> torch.device:
        return torch.device("cpu")

    def observations(self, batch: Mapping[str, Tensor], modalities: Sequence[str] | None = None) -> dict[str, Tensor]:
        """``{modality: batch[modality_key(modality)]}`` for the input modalities (or ``modalities``)."""
        out = {}
        for m in modalities or self.input_modalities:
            key = modality_key(m)
            if key not in batch:
                raise KeyError(f"the batch has no {key} (modality {m!r}); it has {sorted(k for k in batch if k.startswith('observation'))}")
            out[m] = batch[key]
        return out

    @abstractmethod
    def filter(self, obs: Mapping[str, Tensor], actions: Tensor, is_first: Tensor | None = None) -> Tensor:
        """Latents ``[B, T, D]`` of observation sequences ``{m: [B, T, ...]}`` under ``actions [B, T, A]``."""

    @abstractmethod
    def filter_step(self, latent: Tensor | None, obs: Mapping[str, Tensor], prev_action: Tensor | None) -> Tensor:
        """``[B, D]`` after one more observation ``{m: [B, ...]}``; ``prev_action`` is the action since ``latent``."""

    @abstractmethod
    def imagine(self, latent: Tensor, actions: Tensor, sample: bool = False) -> Tensor:
        """Open-loop latents ``[B, H, D]`` from ``latent [B, D]`` under ``actions [B, H, A]``."""

    @abstractmethod
    def margin(self, latent: Tensor) -> Tensor:
        """Failure margin ``l(latent)`` of shape ``latent.shape[:-1]`` (unsafe iff ``< 0``)."""

    def failure_probability(self, latent: Tensor, temperature: float = 1.0) -> Tensor:
        return failure_probability(self.margin(latent), temperature)

    @property
    def has_continuation(self) -> bool:
        """Whether :meth:`continuation` predicts anything (the model has a continuation head)."""
        return False

    def continuation(self, latent: Tensor) -> Tensor | None:
        """``P(the episode goes on)`` through the world-model step that led to each latent, shape
        ``latent.shape[:-1]``; ``None`` when the model has no continuation head (every imagined step goes
        on). Imagination uses it to stop where the env would have terminated the episode."""
        return None

    @abstractmethod
    def encode_modalities(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Per input modality the encoder's embedding ``{m: [N, E_m]}`` of single frames ``{m: [N, ...]}``."""

    def decode(self, latent: Tensor, targets: Sequence[str] | None = None) -> dict[str, Tensor]:
        raise NotImplementedError(f"{type(self).__name__} has no decoder")
