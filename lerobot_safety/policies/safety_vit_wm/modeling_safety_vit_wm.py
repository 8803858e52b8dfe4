"""``safety_vit_wm``: the ViT world model of :mod:`lerobot_safety.world_models.vit` as a LeRobot policy type.

Trained by the stock ``lerobot-train`` in phases (see the configuration module); ``forward`` returns the
loss of the configured phase, ``update`` (called by ``lerobot-train`` after every optimiser step) keeps the
EMA of the predictor. Saved and loaded as safetensors, strictly. Not a controller: ``select_action``
raises; shields use :attr:`SafetyViTWMPolicy.world_model` (the world-model protocol).
"""

from __future__ import annotations

import logging
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors.torch import load_file
from torch import Tensor, nn

from lerobot_safety.checkpoints import (
    CheckpointMismatchError,
    StrictPretrainedLoading,
    load_state_dict_strict,
)
from lerobot_safety.data.splits import split_episodes
from lerobot_safety.policies.safety_rssm.modeling_safety_rssm import WorldModelIsNotAPolicyError
from lerobot_safety.world_models.base import STATE_MODALITY, modality_key
from lerobot_safety.world_models.vit import (
    ConvPatchAutoencoder,
    HubPatchEncoder,
    ViTLatentWorldModel,
    ViTWorldModel,
    ViTWorldModelConfig,
)

from .configuration_safety_vit_wm import CONV_ENCODER, SafetyViTWMConfig

logger = logging.getLogger(__name__)

def build_encoder(spec: str, image_shape: tuple[int, ...], config: SafetyViTWMConfig) -> nn.Module:
    """A ``conv`` patch autoencoder or a ``transformers`` backbone (Hub id or local folder)."""
    if spec == CONV_ENCODER:
        return ConvPatchAutoencoder(image_shape, config.conv_patch, config.conv_dim, config.conv_hidden)
    return HubPatchEncoder(spec, image_size=config.hub_image_size)


class SafetyViTWMPolicy(StrictPretrainedLoading, PreTrainedPolicy):
    """Frozen patch encoders + :class:`ViTWorldModel`; ``world_model`` is the protocol view. Loading is
    strict (:class:`~lerobot_safety.checkpoints.StrictPretrainedLoading`)."""

    config_class = SafetyViTWMConfig
    name = "safety_vit_wm"

    def __init__(self, config: SafetyViTWMConfig, dataset_stats: Any = None, dataset_meta: Any = None,
                 **kwargs: Any):
        super().__init__(config)
        if dataset_meta is not None and config.failure_key not in dataset_meta.features:
            raise ValueError(f"the dataset has no safety label {config.failure_key!r} "
                             f"(features: {sorted(dataset_meta.features)})")
        config.validate_features()
        shapes = {m: tuple(config.feature_of(m).shape) for m in config.image_modalities}
        self.encoders = nn.ModuleDict({m: build_encoder(spec, shapes[m], config)
                                       for m, spec in config.encoder_specs.items()})
        with torch.no_grad():  # token grids of the encoders, from one blank frame
            grids = {m: enc.eval()(torch.zeros(1, *shapes[m])).shape[1:] for m, enc in self.encoders.items()}
        n, e = grids[config.rgb_modality]
        action = config.output_features.get(ACTION) if config.output_features else None
        if action is None:
            raise ValueError(f"the policy config has no `{ACTION}` output feature")
        # every other field of ViTWorldModelConfig has a same-named field in SafetyViTWMConfig
        derived = {"num_tokens", "token_dim", "tactile_dim", "state_dim", "action_dim"}
        core = ViTWorldModelConfig(
            num_tokens=int(n), token_dim=int(e),
            tactile_dim=int(grids[config.tactile_modality][1]) if config.use_tactile else config.tactile_embed_dim,
            state_dim=int(config.feature_of(STATE_MODALITY).shape[0]), action_dim=int(action.shape[0]),
            **{f.name: getattr(config, f.name) for f in fields(ViTWorldModelConfig) if f.name not in derived},
        )
        self.model = ViTWorldModel(core, ema_decay=config.ema_decay)
        self.world_model = ViTLatentWorldModel(self.model, self.encoders, shapes, config.rgb_modality,
                                               config.tactile_modality, config.frame_skip)
        if config.val_episodes is None and config.val_fraction > 0 and dataset_meta is not None:
            total = int(dataset_meta.total_episodes)
            if total < 2:
                raise ValueError(f"val_fraction={config.val_fraction} needs >= 2 episodes, the dataset has {total}")
            config.val_episodes = split_episodes(range(total), {"train": 1 - config.val_fraction,
                                                                "val": config.val_fraction}, seed=config.split_seed)["val"]
        self.register_buffer("_val_episodes", torch.as_tensor(config.val_episodes or [], dtype=torch.long),
                             persistent=False)
        if not self.loading_pretrained():
            self._init_from_previous_phase()
        self._freeze_for_phase()

    # ------------------------------------------------------------------ phases
    def _init_from_previous_phase(self) -> None:
        cfg = self.config
        untrained = [m for m, s in cfg.encoder_specs.items() if s == CONV_ENCODER]
        if cfg.init_from is None:
            if cfg.phase != "encoder" and untrained:
                raise ValueError(f"the conv patch encoders of {untrained} are untrained: run phase 'encoder' first and "
                                 "pass its pretrained_model folder as init_from")
            return
        file = Path(cfg.init_from) / "model.safetensors"
        if not file.is_file():
            raise FileNotFoundError(f"init_from={cfg.init_from} has no model.safetensors")
        try:
            load_state_dict_strict(self, load_file(str(file)), f"init_from {file}")
        except CheckpointMismatchError as err:
            raise ValueError(f"init_from {file} is not a safety_vit_wm run with this architecture: {err}") from err
        if cfg.phase == "world_model":
            self.model.reset_ema()
        logger.info(f"safety_vit_wm: phase {cfg.phase!r} starts from {file}")

    def trainable_modules(self) -> list[nn.Module]:
        phase = self.config.phase
        if phase == "encoder":
            return [enc for m, enc in self.encoders.items() if self.config.encoder_specs[m] == CONV_ENCODER]
        return [self.model.dynamics] if phase == "world_model" else [self.model.classifier]

    def _freeze_for_phase(self) -> None:
        self.requires_grad_(False)
        for module in self.trainable_modules():
            module.requires_grad_(True)

    def train(self, mode: bool = True) -> SafetyViTWMPolicy:
        super().train(mode)
        trained = {id(m) for m in self.trainable_modules()}
        for enc in self.encoders.values():  # frozen encoders stay in eval mode (no dropout)
            if id(enc) not in trained:
                enc.eval()
        return self

    def get_optim_params(self) -> list[dict[str, Any]]:
        cfg = self.config
        if cfg.phase == "encoder":
            return [{"params": [p for m in self.trainable_modules() for p in m.parameters()], "lr": cfg.encoder_lr}]
        if cfg.phase == "failure_head":
            return [{"params": list(self.model.classifier.parameters()), "lr": cfg.classifier_lr}]
        dyn = self.model.dynamics
        action = list(dyn.action_encoder.parameters())
        ids = {id(p) for p in action}
        return [{"params": [p for p in dyn.parameters() if id(p) not in ids], "lr": cfg.optimizer_lr},
                {"params": action, "lr": cfg.action_encoder_lr}]

    def update(self) -> None:
        """Called by ``lerobot-train`` after each optimiser step: the EMA of the predictor, the head's step count."""
        if self.config.phase == "world_model":
            self.model.update_ema()
        elif self.config.phase == "failure_head":
            self.model.failure_head_steps += 1

    # ------------------------------------------------------------------ LeRobot API
    def reset(self) -> None:
        pass

    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        raise WorldModelIsNotAPolicyError("safety_vit_wm is a world model, not a controller: wrap it in a shield")

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        raise WorldModelIsNotAPolicyError("safety_vit_wm is a world model, not a controller: wrap it in a shield")

    def _pad(self, batch: dict[str, Tensor], keys: list[str], shape: tuple[int, int], device) -> Tensor:
        pad = torch.zeros(shape, dtype=torch.bool, device=device)
        for key in keys:
            flag = batch.get(f"{key}_is_pad")
            if flag is not None:
                pad |= flag.reshape(shape).to(device=device, dtype=torch.bool)
        return pad

    def _val_rows(self, batch: dict[str, Tensor], b: int, device) -> Tensor:
        if self._val_episodes.numel() == 0:
            return torch.zeros(b, dtype=torch.bool, device=device)
        if "episode_index" not in batch:
            raise KeyError("the batch has no episode_index, needed to hold out the validation episodes")
        ep = torch.as_tensor(batch["episode_index"], device=device).reshape(b, -1)[:, 0].long()
        return torch.isin(ep, self._val_episodes.to(device))

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        if reduction != "mean":
            raise NotImplementedError("safety_vit_wm computes window losses; per-sample weighting is not supported")
        cfg = self.config
        if cfg.phase == "encoder":
            losses = {f"recon_{m}": self.encoders[m].reconstruction_loss(batch[modality_key(m)])
                      for m, spec in cfg.encoder_specs.items() if spec == CONV_ENCODER}
            loss = sum(losses.values())
            return loss, {k: float(v.detach()) for k, v in losses.items()}
        if cfg.failure_key not in batch:
            raise KeyError(f"the batch has no safety label {cfg.failure_key!r}; is this a safety dataset?")
        actions = batch[ACTION]
        if actions.dim() != 3:
            raise ValueError(f"expected action windows [B, T, A], got {tuple(actions.shape)}: train with lerobot-train")
        b, t = actions.shape[:2]
        offsets = torch.as_tensor(cfg.window_indices(), device=actions.device)
        pad = self._pad(batch, [*cfg.input_keys, ACTION, cfg.failure_key], (b, t), actions.device)
        before_start = pad & (offsets < 0)[None]  # copies of the first frame: zero actions between them
        actions = actions.masked_fill(before_start[..., None], 0.0)
        tokens, states, tactile = self.world_model.encode_frames(
            {m: batch[modality_key(m)] for m in self.world_model.input_modalities})
        h = cfg.history
        tactile = tactile[:, h - 1]
        is_val = self._val_rows(batch, b, actions.device)
        if cfg.phase == "world_model":
            args = (tokens, states, actions, tactile)
            valid = ~pad[:, 1:]
            fn = self.model.world_model_loss
        else:
            labels = batch[cfg.failure_key].reshape(b, t)[:, h - 1:]
            args = (tokens, states, actions, tactile, labels)
            valid = ~pad[:, h - 1:]
            fn = self.model.failure_loss
        train = ~is_val
        if train.any():
            loss, metrics = fn(*(x[train] for x in args), valid[train])
        else:  # a batch of validation windows only
            loss = sum(p.sum() for m in self.trainable_modules() for p in m.parameters()) * 0.0
            metrics = {}
        log = {k: float(v) for k, v in metrics.items()}
        if is_val.any():
            with torch.no_grad():
                vloss, vmetrics = fn(*(x[is_val] for x in args), valid[is_val])
            log.update({"val_loss": float(vloss), **{f"val_{k}": float(v) for k, v in vmetrics.items()}})
        return loss, log
