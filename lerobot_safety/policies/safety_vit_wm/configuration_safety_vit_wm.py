"""Configuration of the ``safety_vit_wm`` policy type: the DINO-WM-style ViT world model of
:mod:`lerobot_safety.world_models.vit` (frozen patch encoders, tactile AdaLN predictor, failure classifier).

Defaults are the paper profile of METHOD.md ("ViT WM"); :data:`CPU_PROFILE` is the small profile that trains
on a CPU (its patch encoders are trained here). Training is in phases, one ``lerobot-train`` run each, every
run after the first loading the previous run's weights from ``init_from`` (a ``pretrained_model`` folder,
loaded strictly):

================  ================================================  ======================================
``phase``         what trains (everything else is frozen)           training windows (``k = frame_skip``)
================  ================================================  ======================================
``encoder``       the ``conv`` patch autoencoders (pixel MSE)       single frames
``world_model``   state / action / tactile embeddings + predictor   ``H + 1`` frames at offsets
                  (one-step teacher forcing; EMA kept)              ``k * (-(H-1) .. 1)``
``failure_head``  the failure classifier, on windows the frozen     ``failure_window`` frames at offsets
                  world model imagines (H observed, the rest open   ``k * (-(H-1) .. failure_window - H)``
                  loop, tactile held fixed); BCE on the labels
================  ================================================  ======================================

An encoder is ``"conv"`` (:class:`~lerobot_safety.world_models.vit.ConvPatchAutoencoder`, needs the
``encoder`` phase) or a ``transformers`` model id / local folder loaded with ``AutoModel.from_pretrained``
(safetensors only, no remote code). Windows that start near an episode start are padded by LeRobot with
copies of the first frame; their actions are zeroed, the convention of a fresh filter (see
:mod:`lerobot_safety.world_models.vit`). ``use_tactile=false`` is the RGB-only variant (tactile input zeroed,
the tactile stream is not read).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE

from lerobot_safety.policies.features import check_modality_feature
from lerobot_safety.world_models.base import STATE_MODALITY, modality_key

PHASES = ("encoder", "world_model", "failure_head")
CONV_ENCODER = "conv"

CPU_PROFILE: dict[str, Any] = {
    "rgb_encoder": CONV_ENCODER, "tactile_encoder": CONV_ENCODER, "image_size": 32, "conv_patch": 8,
    "conv_dim": 32, "conv_hidden": 16, "tactile_embed_dim": 32, "predictor_dim": 64, "depth": 2, "heads": 4,
    "mlp_dim": 128, "classifier_hidden": 64, "warmup_steps": 50, "decay_steps": 2000,
    "optimizer_lr": 1e-3, "action_encoder_lr": 2e-3, "classifier_lr": 1e-3, "encoder_lr": 1e-3,
}
"""The CPU profile (32x32 images, 16 tokens of width 32, a 2-block predictor of width 64): a dict of field
overrides, ``SafetyViTWMConfig(**CPU_PROFILE)`` or ``--policy.<field>=<value>`` on the command line."""


@PreTrainedConfig.register_subclass("safety_vit_wm")
@dataclass
class SafetyViTWMConfig(PreTrainedConfig):
    """Hyper-parameters of the ViT world model (defaults: the paper profile of METHOD.md)."""

    # ---- training phase
    phase: str = "world_model"
    init_from: str | None = None  # pretrained_model folder of the previous phase

    # ---- data
    rgb_modality: str = "rgb"
    tactile_modality: str = "tactile"
    use_tactile: bool = True
    image_size: int | None = 224  # expected dataset image height = width (None: any)
    history: int = 3
    frame_skip: int = 2
    failure_window: int = 16
    failure_key: str = "observation.failure"
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # the patch encoders take [0, 1] images
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    drop_n_last_frames: int = 0
    val_fraction: float = 0.1
    split_seed: int = 0
    val_episodes: list[int] | None = None

    # ---- patch encoders (frozen outside the encoder phase)
    # paper: DINOv3-S for RGB and AnyTouch 2 for tactile; DINOv2-small is the transformers-native stand-in
    rgb_encoder: str = "facebook/dinov2-small"
    tactile_encoder: str = "facebook/dinov2-small"
    hub_image_size: int | None = 224  # Hub encoders see images resized to this size (None: as recorded)
    conv_patch: int = 16
    conv_dim: int = 384
    conv_hidden: int = 64

    # ---- predictor and classifier
    state_embed_dim: int = 8
    action_embed_dim: int = 10
    tactile_embed_dim: int = 128
    predictor_dim: int = 384
    depth: int = 6
    heads: int = 16
    mlp_dim: int = 2048
    classifier_hidden: int = 256
    state_loss_scale: float = 1.0
    # False: the method's BCE, a mean over every frame of the windows. True: the mean over the failure frames
    # and the mean over the safe frames, averaged (a rare failure label then weighs as much as the rest).
    failure_class_balance: bool = False

    # ---- optimisation: AdamW, linear warm-up + cosine decay, EMA of the predictor
    optimizer_lr: float = 1e-4  # predictor
    action_encoder_lr: float = 2e-4
    classifier_lr: float = 1e-4
    encoder_lr: float = 1e-4  # conv patch autoencoders (encoder phase)
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.01
    grad_clip_norm: float = 1.0
    warmup_steps: int = 2000
    decay_steps: int = 20000
    decay_lr_ratio: float = 0.1
    ema_decay: float = 0.999

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {self.phase!r}")
        if self.history < 1 or self.frame_skip < 1:
            raise ValueError(f"history and frame_skip must be >= 1, got {self.history}, {self.frame_skip}")
        if self.failure_window <= self.history:
            raise ValueError(f"failure_window ({self.failure_window}) must exceed history ({self.history})")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.predictor_dim % self.heads:
            raise ValueError(f"predictor_dim {self.predictor_dim} is not divisible by heads {self.heads}")
        if self.failure_key == OBS_ENV_STATE or not self.failure_key.startswith("observation."):
            raise ValueError(f"failure_key must be an `observation.*` label key, got {self.failure_key!r}")
        if self.phase == "failure_head" and not self.init_from:
            raise ValueError("phase 'failure_head' trains on a frozen world model: set init_from to the "
                             "pretrained_model folder of the world_model run")
        if self.phase == "encoder" and CONV_ENCODER not in self.encoder_specs.values():
            raise ValueError("phase 'encoder' trains the 'conv' patch encoders, but none is configured")

    # ---- modalities
    @property
    def image_modalities(self) -> list[str]:
        return [self.rgb_modality] + ([self.tactile_modality] if self.use_tactile else [])

    @property
    def encoder_specs(self) -> dict[str, str]:
        specs = {self.rgb_modality: self.rgb_encoder}
        if self.use_tactile:
            specs[self.tactile_modality] = self.tactile_encoder
        return specs

    @property
    def input_keys(self) -> list[str]:
        return [modality_key(m) for m in [*self.image_modalities, STATE_MODALITY]]

    def validate_features(self) -> None:
        """Check the dataset's features and prune ``input_features`` to the model inputs."""
        available = dict(self.input_features or {})
        for m in [*self.image_modalities, STATE_MODALITY]:
            conv = self.encoder_specs.get(m) == CONV_ENCODER
            check_modality_feature(m, available.get(modality_key(m)), available=f"it has {sorted(available)}",
                                   image_size=self.image_size, multiple=self.conv_patch if conv else 1,
                                   multiple_reason=f"for the conv patch encoder (conv_patch={self.conv_patch})")
        if self.output_features:
            act = self.output_features.get(ACTION)
            if act is None or len(act.shape) != 1:
                raise ValueError(f"the dataset must have a 1-D `{ACTION}` feature, got {self.output_features}")
        self.input_features = {k: available[k] for k in self.input_keys}

    def feature_of(self, modality: str) -> PolicyFeature:
        return self.input_features[modality_key(modality)]

    # ---- LeRobot hooks
    def window_indices(self) -> list[int] | None:
        """Frame offsets of a training window of the current phase (``None``: single frames)."""
        k, h = self.frame_skip, self.history
        if self.phase == "encoder":
            return None
        last = 1 if self.phase == "world_model" else self.failure_window - h
        return [k * i for i in range(-(h - 1), last + 1)]

    @property
    def observation_delta_indices(self) -> list[int] | None:
        return self.window_indices()

    @property
    def action_delta_indices(self) -> list[int] | None:
        return self.window_indices()

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, betas=self.optimizer_betas, eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.grad_clip_norm)

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        # LambdaLR scales every param group's own lr by the same factor (peak 1, floor decay_lr_ratio)
        return CosineDecayWithWarmupSchedulerConfig(num_warmup_steps=self.warmup_steps,
                                                    num_decay_steps=self.decay_steps, peak_lr=1.0,
                                                    decay_lr=self.decay_lr_ratio)
