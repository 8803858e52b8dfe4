"""``safety_rssm``: the RSSM world model of :mod:`lerobot_safety.world_models.rssm` as a LeRobot policy type.

It is trained by the stock ``lerobot-train`` (``forward`` returns the world-model loss) and saved / loaded
as safetensors with ``save_pretrained`` / ``from_pretrained``. It is *not* a controller: ``select_action``
raises :class:`WorldModelIsNotAPolicyError`; shields and safety filters hold the policy, use
:attr:`SafetyRSSMPolicy.model` (the batched RSSM API) or :meth:`SafetyRSSMPolicy.observe_step` for
online filtering, and produce the actions themselves.

Units: batches come from the policy's preprocessor, so images are in ``[0, 1]`` and
``observation.state`` / ``action`` are standardised with the dataset statistics (the postprocessor maps
actions back to env units).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_IMAGES
from torch import Tensor

from lerobot_safety.checkpoints import (  # noqa: F401  (CheckpointMismatchError: re-exported)
    CheckpointMismatchError,
    StrictPretrainedLoading,
)
from lerobot_safety.data.episode_ends import ends_of_terminated_episodes
from lerobot_safety.data.splits import split_episodes
from lerobot_safety.world_models.rssm import RSSM, STATE_MODALITY, LatentState, RSSMConfig, RSSMWorldModel

from .configuration_safety_rssm import SafetyRSSMConfig, modality_key

logger = logging.getLogger(__name__)

class WorldModelIsNotAPolicyError(RuntimeError):
    """Raised by ``select_action`` / ``predict_action_chunk`` of a bare world model."""


def rssm_config_from_policy_config(config: SafetyRSSMConfig) -> RSSMConfig:
    """The pure-torch :class:`RSSMConfig` of a validated :class:`SafetyRSSMConfig`."""
    modalities = dict.fromkeys(config.model_input_modalities + config.reconstruction_targets)
    image_shapes, vector_dims = {}, {}
    for m in modalities:
        shape = tuple(config.feature_of(m).shape)
        if m == STATE_MODALITY:
            vector_dims[m] = int(shape[0])
        else:
            image_shapes[m] = shape
    action = config.output_features.get(ACTION) if config.output_features else None
    if action is None:
        raise ValueError(f"the policy config has no `{ACTION}` output feature (is the dataset a safety dataset?)")
    return RSSMConfig(
        action_dim=int(action.shape[0]),
        image_shapes=image_shapes,
        vector_dims=vector_dims,
        input_modalities=tuple(config.model_input_modalities),
        reconstruction_targets=tuple(config.reconstruction_targets),
        **config.hyper_params(),
    )


class SafetyRSSMPolicy(StrictPretrainedLoading, PreTrainedPolicy):
    """DreamerV3-style RSSM world model with a failure-margin head ``l(z)`` (unsafe iff ``l(z) < 0``).

    ``forward(batch)`` filters the ``[B, seq_len]`` windows of a ``lerobot-train`` batch and returns the
    world-model loss on the training episodes plus logging metrics; windows of ``config.val_episodes``
    are excluded from the loss and yield the ``val_*`` metrics (posterior mean, no gradient).
    """

    config_class = SafetyRSSMConfig
    name = "safety_rssm"

    def __init__(
        self,
        config: SafetyRSSMConfig,
        dataset_stats: Mapping[str, Mapping[str, Tensor]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ):
        super().__init__(config)
        if dataset_meta is not None:
            self._check_dataset(config, dataset_meta)
        config.validate_features()
        self.model = RSSM(rssm_config_from_policy_config(config))
        # the world-model protocol view (no parameters of its own), on the model's clock
        self.world_model = RSSMWorldModel(self.model, frame_skip=config.frame_skip)
        if config.image_normalization == "dataset_stats":
            self._set_image_stats(dataset_stats)
        if config.val_episodes is None and config.val_fraction > 0 and dataset_meta is not None:
            config.val_episodes = self._resolve_val_episodes(config, int(dataset_meta.total_episodes))
        self.register_buffer("_val_episodes", torch.as_tensor(config.val_episodes or [], dtype=torch.long),
                             persistent=False)
        self._latent: LatentState | None = None

    # ------------------------------------------------------------------------- construction helpers
    @staticmethod
    def _check_dataset(config: SafetyRSSMConfig, dataset_meta: Any) -> None:
        features = dataset_meta.features
        if config.failure_key not in features:
            raise ValueError(
                f"the dataset has no safety label {config.failure_key!r} (features: {sorted(features)}); "
                "record it with `lerobot-safety record` or set --policy.failure_key"
            )
        if tuple(features[config.failure_key]["shape"]) != (1,):
            raise ValueError(f"{config.failure_key} must have shape (1,), got {features[config.failure_key]['shape']}")
        if config.continue_head and config.terminal_key not in features:
            raise ValueError(
                f"continue_head=True needs the per-frame label {config.terminal_key!r} (which episodes the env "
                "terminated), and the dataset has none: record it with `lerobot-safety record --terminal`, or "
                "set --policy.continue_head=false"
            )

    @staticmethod
    def _resolve_val_episodes(config: SafetyRSSMConfig, total_episodes: int) -> list[int]:
        if total_episodes < 2:
            raise ValueError(
                f"val_fraction={config.val_fraction} needs at least 2 episodes, the dataset has {total_episodes}; "
                "set --policy.val_fraction=0 to train without validation"
            )
        split = split_episodes(range(total_episodes), {"train": 1.0 - config.val_fraction, "val": config.val_fraction},
                               seed=config.split_seed)
        logger.info(f"safety_rssm: validation episodes (seed {config.split_seed}): {split['val']}")
        return split["val"]

    def _set_image_stats(self, dataset_stats: Mapping[str, Mapping[str, Tensor]] | None) -> None:
        if dataset_stats is None:
            if self.loading_pretrained():
                return  # the checkpoint's normalisation buffers are loaded right after construction
            raise ValueError("image_normalization='dataset_stats' needs dataset_stats when building a new model")
        for m in self.model.config.image_shapes:
            key = modality_key(m)
            stats = dataset_stats.get(key)
            if stats is None or "mean" not in stats or "std" not in stats:
                raise ValueError(f"dataset_stats has no mean/std for {key}")
            self.model.set_image_normalization(m, stats["mean"], torch.as_tensor(stats["std"]).clamp_min(1e-3))

    # ------------------------------------------------------------------------- LeRobot API
    def get_optim_params(self) -> list[dict[str, Any]]:
        """Two Adam param groups: the world model (``optimizer_lr``) and the margin head (``margin_lr``)."""
        return [
            {"params": self.model.world_model_parameters()},
            {"params": self.model.margin_parameters(), "lr": self.config.margin_lr},
        ]

    def reset(self) -> None:
        """Forget the online latent of :meth:`observe_step` (call at every env reset)."""
        self._latent = None

    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        raise WorldModelIsNotAPolicyError(self._not_a_policy_message())

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        raise WorldModelIsNotAPolicyError(self._not_a_policy_message())

    @staticmethod
    def _not_a_policy_message() -> str:
        return (
            "safety_rssm is a world model, not a controller: it has no actions to select. Wrap it in a shield "
            "or safety filter (e.g. the latent HJ filter or model-predictive shielding of lerobot_safety.shields) "
            "together with a nominal policy, and run that wrapper instead."
        )

    # ------------------------------------------------------------------------- batches
    def observations(self, batch: Mapping[str, Tensor], modalities: list[str] | None = None) -> dict[str, Tensor]:
        """``{modality: tensor}`` of the model inputs and reconstruction targets from a LeRobot batch."""
        modalities = modalities or list(dict.fromkeys(self.config.model_input_modalities + self.config.reconstruction_targets))
        out = {}
        for m in modalities:
            key = modality_key(m)
            if key not in batch:
                have = sorted(k for k in batch if k.startswith(OBS_IMAGES)) + ([k for k in batch if k == modality_key(STATE_MODALITY)])
                raise KeyError(f"the batch has no {key} (modality {m!r}); it has {have}")
            out[m] = batch[key]
        return out

    def _valid_mask(self, batch: Mapping[str, Tensor], batch_size: int, steps: int, device: torch.device) -> Tensor:
        """``[B, T]`` True on real frames: False where any used key is padded past the episode end."""
        keys = [*self.config.input_keys, *self.config.target_keys, ACTION, self.config.failure_key]
        if self.config.continue_head:
            keys.append(self.config.terminal_key)
        pad = torch.zeros(batch_size, steps, dtype=torch.bool, device=device)
        for key in dict.fromkeys(keys):
            flag = batch.get(f"{key}_is_pad")
            if flag is not None:
                pad |= flag.reshape(batch_size, steps).to(device=device, dtype=torch.bool)
        return ~pad

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """World-model loss on the training windows of ``batch`` and metrics (train and ``val_*``).

        ``batch`` holds ``[B, T, ...]`` windows of every model modality, ``action`` ``[B, T, A]``, the
        label ``[B, T, 1]``, the ``*_is_pad`` flags and ``episode_index`` ``[B]``.
        """
        if reduction != "mean":
            raise NotImplementedError("safety_rssm computes sequence losses; per-sample weighting is not supported")
        cfg = self.config
        if cfg.failure_key not in batch:
            raise KeyError(f"the batch has no safety label {cfg.failure_key!r}; is this a safety dataset?")
        obs = self.observations(batch)
        actions = batch[ACTION]
        if actions.dim() != 3:
            raise ValueError(
                f"expected action windows [B, T, A] (seq_len={cfg.seq_len}), got {tuple(actions.shape)}: "
                "train with lerobot-train, which loads windows through the config's delta indices"
            )
        batch_size, steps = actions.shape[:2]
        failure = batch[cfg.failure_key].reshape(batch_size, steps)
        valid = self._valid_mask(batch, batch_size, steps, actions.device)
        is_val = self._val_rows(batch, batch_size, actions.device)
        terminal = None
        if cfg.continue_head:
            if cfg.terminal_key not in batch:
                raise KeyError(f"the batch has no {cfg.terminal_key!r}, the labels of the continuation head")
            terminal = ends_of_terminated_episodes(batch[cfg.terminal_key].reshape(batch_size, steps), ~valid)

        log: dict[str, float] = {}
        train_rows = ~is_val
        if train_rows.any():
            rows = train_rows if not train_rows.all() else slice(None)
            res = self.model.loss(_rows(obs, rows), actions[rows], failure[rows], valid[rows],
                                  terminal=None if terminal is None else terminal[rows])
            loss = res.loss
            log.update({k: float(v) for k, v in res.metrics.items() if k != "loss"})
        else:  # a batch of validation windows only: a zero loss that still reaches the parameters
            loss = sum(p.sum() for p in self.model.margin_parameters()) * 0.0
        if is_val.any():
            with torch.no_grad():
                res = self.model.loss(_rows(obs, is_val), actions[is_val], failure[is_val], valid[is_val], sample=False,
                                      terminal=None if terminal is None else terminal[is_val])
            log.update({f"val_{k}": float(v) for k, v in res.metrics.items()})
            log["val_frames"] = float(valid[is_val].sum())
        return loss, log

    def _val_rows(self, batch: Mapping[str, Tensor], batch_size: int, device: torch.device) -> Tensor:
        if self._val_episodes.numel() == 0:
            return torch.zeros(batch_size, dtype=torch.bool, device=device)
        episodes = batch.get("episode_index")
        if episodes is None:
            raise KeyError("the batch has no episode_index, needed to hold out the validation episodes "
                           "(set --policy.val_fraction=0 to train without validation)")
        episodes = torch.as_tensor(episodes, device=device).reshape(batch_size, -1)[:, 0].long()
        return torch.isin(episodes, self._val_episodes.to(device))

    # ------------------------------------------------------------------------- online filtering
    @torch.no_grad()
    def observe_step(self, batch: Mapping[str, Tensor], prev_action: Tensor | None = None) -> LatentState:
        """Update and return the online posterior with one preprocessed observation ``[B, ...]``.

        ``prev_action`` is the (normalised) action applied since the previous call; ``None`` (or after
        :meth:`reset`) starts a new episode. Uses the posterior mean (deterministic filtering). With
        ``config.frame_skip = k > 1`` call it every ``k``-th env step only, with the env action executed
        right after the previous call (:mod:`lerobot_safety.world_models.base`).
        """
        obs = self.observations(batch, self.config.model_input_modalities)
        if self._latent is None:
            prev_action = None
        self._latent, _ = self.model.filter_step(self._latent, obs, prev_action, sample=False)
        return self._latent


def _rows(obs: Mapping[str, Tensor], rows: Tensor | slice) -> dict[str, Tensor]:
    return {m: x[rows] for m, x in obs.items()}
