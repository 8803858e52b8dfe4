"""Configuration of the ``safety_rssm`` policy type: a DreamerV3-style RSSM world model with a failure margin.

The three world models of METHOD.md are configurations of this one type:

==========  =====================  ==========================  ===================================
variant     ``input_modalities``   ``reconstruction_targets``  purpose
==========  =====================  ==========================  ===================================
RGB         ``["rgb"]``            ``["rgb"]``                 baseline (estimation gap)
MM          ``["rgb", "ir"]``      ``["rgb", "ir"]``           extra sensor at deployment
RGB-MM      ``["rgb"]``            ``["rgb", "ir"]``           privileged multimodal supervision
==========  =====================  ==========================  ===================================

A modality ``m`` is the dataset key ``observation.images.<m>``; the name ``state`` denotes
``observation.state`` (set ``use_state`` to feed it to the encoder; list it in
``reconstruction_targets`` to reconstruct it). The safety label (``failure_key``) and the privileged
``observation.environment_state`` are never inputs: :meth:`SafetyRSSMConfig.validate_features` prunes
``input_features`` to the configured inputs, and the reconstruction targets that are not inputs are kept
in ``reconstruction_features``.

Training data: ``lerobot-train`` loads, for every sampled frame, a window of ``seq_len`` frames
``frame_skip`` apart (``observation_delta_indices = action_delta_indices = [0, k, ..., (seq_len - 1) k]``,
:func:`~lerobot_safety.world_models.base.wm_frame_offsets`). ``frame_skip = k`` is the world model's time
step in env steps (15 Hz data with ``k = 5``: a 3 Hz model). The action of the step from frame ``t`` to
``t + k`` is the env action *at the kept frame*, ``a_t`` (subsampled, not the mean of the ``k`` actions:
see :mod:`lerobot_safety.world_models.base` for why; the shields and diagnostics use the same rule through
:func:`~lerobot_safety.world_models.base.subsample_actions`). Kept frames past the end of the episode are
padded and masked out of every loss via the ``*_is_pad`` flags, so a window never crosses into the next
episode; a window starting within the last ``(seq_len - 1) k`` frames of an episode is partly padded (set
``drop_n_last_frames`` to skip such starts). ``val_episodes`` are whole episodes, so strided windows of a
validation episode stay in it.

Validation inside the stock training loop: the episodes listed in ``val_episodes`` (resolved once from
``val_fraction`` and ``split_seed`` with :func:`lerobot_safety.data.splits.split_episodes` when the policy
is first built on a dataset, then saved with every checkpoint, so ``--resume`` keeps the same split) are
excluded from the loss and instead produce the ``val_*`` metrics that ``lerobot-train`` logs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES

from lerobot_safety.policies.features import check_modality_feature
from lerobot_safety.world_models.base import STATE_MODALITY, check_frame_skip, modality_key, wm_frame_offsets
from lerobot_safety.world_models.rssm import RSSMHyperParams

IMAGE_NORMALIZATIONS = ("fixed", "dataset_stats")


@PreTrainedConfig.register_subclass("safety_rssm")
@dataclass
class SafetyRSSMConfig(PreTrainedConfig, RSSMHyperParams):
    """Hyper-parameters of the RSSM world model (defaults: the paper profile of METHOD.md).

    The architecture and loss fields are inherited from
    :class:`~lerobot_safety.world_models.rssm.RSSMHyperParams` (declared there once, set here as
    ``--policy.<field>``). Sizes: ``cnn_depth`` (channels ``cnn_depth * cnn_multipliers``, one stride-2 conv
    per multiplier), ``mlp_layers`` x ``mlp_units`` after each CNN and in vector encoders/decoders, GRU
    ``deter``, Gaussian ``stoch``, ``hidden`` width of the prior / posterior / GRU-input layers,
    ``margin_units`` of the 2-layer margin head. Loss: see :mod:`lerobot_safety.world_models.rssm`.

    ``margin_scale`` weighs the hinge loss against the reconstruction (summed over pixels, as in
    DreamerV3). The paper profile keeps 1; the short CPU profiles use 100, without which the margin head
    stays at a constant output for the few hundred steps a CPU run lasts (Adam's per-parameter
    normalisation lets the much larger reconstruction gradient set the encoder's updates).
    """

    # ---- data
    seq_len: int = 64  # world-model steps per training window
    # env steps per world-model step (the model's clock; 1: every frame). See the module docstring.
    frame_skip: int = 1
    input_modalities: list[str] = field(default_factory=lambda: ["rgb"])
    reconstruction_targets: list[str] = field(default_factory=lambda: ["rgb"])
    use_state: bool = False
    # Expected image height = width (checked against the dataset); None accepts the dataset's size.
    image_size: int | None = 128
    failure_key: str = "observation.failure"
    # the continuation head's labels (continue_head=True): record the dataset with `lerobot-safety record --terminal`
    terminal_key: str = "observation.terminal"
    # "fixed": DreamerV3's x - 0.5 per modality; "dataset_stats": per-channel mean/std of each modality.
    image_normalization: str = "fixed"
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # images are normalised per modality inside the model
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    # Read by lerobot-train's EpisodeAwareSampler: window starts within the last N frames are skipped.
    drop_n_last_frames: int = 0
    # Image features of reconstruction targets that are not inputs (filled by validate_features).
    reconstruction_features: dict[str, PolicyFeature] = field(default_factory=dict)

    # ---- validation split (by trajectory)
    val_fraction: float = 0.1
    split_seed: int = 0
    val_episodes: list[int] | None = None

    # ---- optimisation (Adam; the margin head has its own learning rate)
    optimizer_lr: float = 1e-4
    margin_lr: float = 5e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    grad_clip_norm: float = 1000.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.input_modalities = list(self.input_modalities)
        self.reconstruction_targets = list(self.reconstruction_targets)
        self.cnn_multipliers = list(self.cnn_multipliers)
        if self.seq_len < 1:
            raise ValueError(f"seq_len must be >= 1, got {self.seq_len}")
        check_frame_skip(self.frame_skip)
        if STATE_MODALITY in self.input_modalities:
            raise ValueError(f"use `use_state=true` instead of listing {STATE_MODALITY!r} in input_modalities")
        if not self.input_modalities:
            raise ValueError("input_modalities must name at least one image modality, e.g. ['rgb']")
        if not self.reconstruction_targets:
            raise ValueError("reconstruction_targets must name at least one modality, e.g. ['rgb']")
        for name, mods in (("input_modalities", self.input_modalities),
                           ("reconstruction_targets", self.reconstruction_targets)):
            if len(set(mods)) != len(mods):
                raise ValueError(f"{name} repeats a modality: {mods}")
        self.check_hyper_params()
        if self.image_normalization not in IMAGE_NORMALIZATIONS:
            raise ValueError(f"image_normalization must be one of {IMAGE_NORMALIZATIONS}, got {self.image_normalization!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.image_size is not None and self.image_size < 1:
            raise ValueError(f"image_size must be positive or null, got {self.image_size}")
        for name, key in (("failure_key", self.failure_key), ("terminal_key", self.terminal_key)):
            if key == OBS_ENV_STATE or not key.startswith("observation."):
                raise ValueError(
                    f"{name} must be an `observation.*` label key (so that lerobot-train loads it as a "
                    f"sequence), got {key!r}"
                )
        if self.drop_n_last_frames < 0:
            raise ValueError(f"drop_n_last_frames must be >= 0, got {self.drop_n_last_frames}")

    # ---- modalities
    @property
    def model_input_modalities(self) -> list[str]:
        """Input modalities of the RSSM core (images, then ``state`` if ``use_state``)."""
        return self.input_modalities + ([STATE_MODALITY] if self.use_state else [])

    @property
    def input_keys(self) -> list[str]:
        return [modality_key(m) for m in self.model_input_modalities]

    @property
    def target_keys(self) -> list[str]:
        return [modality_key(m) for m in self.reconstruction_targets]

    def validate_features(self) -> None:
        """Check the configured modalities against the features and prune ``input_features``.

        On a fresh run ``input_features`` holds every ``observation.*`` feature of the dataset (LeRobot
        fills it); afterwards it holds exactly the model inputs, and ``reconstruction_features`` the image
        targets that are not inputs. Raises ``ValueError`` with the available modalities when a requested
        modality is missing or an image has the wrong size.
        """
        available = {**(self.input_features or {}), **self.reconstruction_features}
        images = sorted(k.removeprefix(f"{OBS_IMAGES}.") for k, ft in available.items() if ft.type is FeatureType.VISUAL)
        stride = 2 ** len(self.cnn_multipliers)
        for role, modalities in (("input", self.model_input_modalities), ("reconstruction target", self.reconstruction_targets)):
            for m in modalities:
                check_modality_feature(
                    m, available.get(modality_key(m)), role=role, available=f"its image modalities are {images}",
                    image_size=self.image_size, multiple=stride,
                    multiple_reason=f"with {len(self.cnn_multipliers)} stride-2 convolutions (cnn_multipliers="
                                    f"{self.cnn_multipliers})",
                )
        if self.output_features is not None and self.output_features:
            act = self.output_features.get(ACTION)
            if act is None or len(act.shape) != 1:
                raise ValueError(f"the dataset must have a 1-D `{ACTION}` feature, got {self.output_features}")
        self.input_features = {k: available[k] for k in self.input_keys}
        self.reconstruction_features = {k: available[k] for k in self.target_keys if k not in self.input_features}
        leaked = {self.failure_key, self.terminal_key, OBS_ENV_STATE} & set(self.input_features)
        if leaked:  # cannot happen after pruning; kept as a guard for future edits
            raise ValueError(f"privileged keys {sorted(leaked)} must never be model inputs")

    def feature_of(self, modality: str) -> PolicyFeature:
        key = modality_key(modality)
        if key in self.input_features:
            return self.input_features[key]
        if key in self.reconstruction_features:
            return self.reconstruction_features[key]
        raise KeyError(f"{key} is neither an input nor a reconstruction feature; call validate_features first")

    # ---- LeRobot hooks
    @property
    def observation_delta_indices(self) -> list[int]:
        return wm_frame_offsets(self.seq_len, self.frame_skip)

    @property
    def action_delta_indices(self) -> list[int]:
        return wm_frame_offsets(self.seq_len, self.frame_skip)

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None
