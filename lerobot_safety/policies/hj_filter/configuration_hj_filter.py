"""Configuration of the ``hj_filter`` policy type: the latent Hamilton-Jacobi safety filter (critic + actor).

``hj_filter`` is trained by the stock ``lerobot-train`` *in the imagination of a frozen, pretrained world
model* given by path (``--policy.world_model_path=PATH``, a ``safety_rssm`` folder)::

    lerobot-train --config_path $(lerobot-safety configs thermal_unicycle/hj_filter_cpu) \
        --policy.world_model_path=outputs/train/rssm_rgb_mm/checkpoints/last/pretrained_model \
        --dataset.root=outputs/datasets/thermal_unicycle_32

Data: ``observation_delta_indices = action_delta_indices = [0, k, ..., (segment_len - 1) k]`` with ``k`` the
world model's ``frame_skip`` (read from its saved config; 1 for every frame), so every sample of a
``lerobot-train`` batch is a uniformly sampled 5-step dataset segment *on the world model's clock*, filtered
exactly like the model's own training windows. ``horizon`` counts imagined world-model steps and ``gamma``
discounts one world-model step (``k`` env steps). The policy filters each
segment with the frozen world model and imagines from its final posterior (see
:mod:`lerobot_safety.policies.hj_filter.modeling_hj_filter`). The DDPG hyper-parameters mirror
:class:`lerobot_safety.hj.HJConfig` (defaults: the paper profile of METHOD.md, "Safe control"); the
``lerobot-train`` ``batch_size`` is the number of *segments* per step, ``hj_batch_size`` the number of
replayed transitions per gradient step.

On a small CPU run ``lerobot-train`` with ``OMP_NUM_THREADS=1``: the networks and the imagination batch are
small, and torch's default intra-op threads oversubscribe a shared 2-core machine (the README's
"Design notes" give the measurement). The CPU profiles use 8 segments x 32 rollouts = 256 imagined rollouts per step
(dataset loading of 5-frame image segments, not imagination, dominates the step time on CPU).

Normalisation: the preprocessor is the world model's own saved preprocessor (state/action standardised
with the world model's dataset statistics, images in ``[0, 1]``), so ``normalization_mapping`` here is
informational only and the dataset statistics ``lerobot-train`` passes are ignored.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

from lerobot_safety.hj.config import HJConfig, HJValueParams
from lerobot_safety.world_models.base import LatentWorldModel, check_frame_skip, wm_frame_offsets

WORLD_MODEL_DIR = "world_model"


def saved_frame_skip(world_model_path: str | Path) -> int:
    """The ``frame_skip`` of a saved world-model folder (its ``config.json``; absent: the protocol's default 1).

    ``lerobot-train`` builds the dataset before the policy, so the segments' delta indices need the world
    model's clock before the world model is loaded; the policy checks it against the loaded model."""
    path = Path(world_model_path) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read the world model's config {path}: {err}") from err
    return check_frame_skip(saved.get("frame_skip", LatentWorldModel.frame_skip))


@PreTrainedConfig.register_subclass("hj_filter")
@dataclass
class HJFilterConfig(PreTrainedConfig, HJValueParams):
    """Hyper-parameters of the latent HJ filter (defaults: paper profile).

    The safety-value and DDPG fields (``margin_lambda``, ``gamma``, ``horizon``, ``bootstrap_at_horizon``,
    network widths, learning rates, ``weight_decay``, ``replay_capacity``, exploration, ``tau``) are
    inherited from :class:`lerobot_safety.hj.config.HJValueParams`, where they are declared once.
    """

    # ---- the frozen world model (a pretrained safety_rssm folder; relative paths are resolved against the
    # folder this config was loaded from, so a saved hj_filter refers to its own copy "world_model")
    world_model_path: str | None = None

    # ---- data: uniformly sampled dataset segments, filtered by the world model into start states
    segment_len: int = 5
    rollouts_per_segment: int = 8  # imagined rollouts per start state (different exploration noise)
    imagine_every: int = 1  # imagination batch every N training steps (a DDPG update every step)

    sample_imagination: bool = True  # sample the world model's stochastic prior while imagining

    # ---- DDPG (the rest: HJValueParams)
    hj_batch_size: int = 512  # replayed transitions per gradient step (HJConfig.batch_size)
    grad_clip_norm: float = 1000.0  # lerobot-train's clipping of the summed critic + actor gradient
    hj_seed: int = 0

    # ---- deployment (select_action is the fallback actor; q_eps is the least-restrictive threshold a
    # shield wrapping this filter should use, paper 0.3)
    q_eps: float = 0.3

    push_to_hub: bool = False
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        self.critic_hidden_dims = [int(h) for h in self.critic_hidden_dims]
        self.actor_hidden_dims = [int(h) for h in self.actor_hidden_dims]
        checks = {
            **self.value_param_checks(self.hj_batch_size),
            "segment_len >= 1": self.segment_len >= 1,
            "rollouts_per_segment >= 1": self.rollouts_per_segment >= 1,
            "imagine_every >= 1": self.imagine_every >= 1,
            "hj_batch_size >= 1": self.hj_batch_size >= 1,
        }
        failed = [name for name, ok in checks.items() if not ok]
        if failed:
            raise ValueError(f"invalid hj_filter config: {', '.join(failed)}")

    def validate_features(self) -> None:
        if self.world_model_path is None:
            raise ValueError(
                "hj_filter needs a frozen pretrained world model: pass --policy.world_model_path=<safety_rssm folder>"
            )

    def hj_config(self) -> HJConfig:
        """The equivalent :class:`lerobot_safety.hj.HJConfig` (imagination, replay, exploration)."""
        return HJConfig(
            **self.value_params(), batch_size=self.hj_batch_size, num_rollouts=1, updates_per_iteration=1,
            iterations=0, seed=self.hj_seed, device=self.device or "cpu",
        )

    @property
    def frame_skip(self) -> int:
        """The world model's ``frame_skip`` (env steps per world-model step), from its saved config."""
        self.validate_features()
        return saved_frame_skip(self.world_model_path)

    @property
    def observation_delta_indices(self) -> list[int]:
        return wm_frame_offsets(self.segment_len, self.frame_skip)

    @property
    def action_delta_indices(self) -> list[int]:
        return wm_frame_offsets(self.segment_len, self.frame_skip)

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        # the actor's lower learning rate is set per parameter group (HJFilterPolicy.get_optim_params)
        return AdamWConfig(lr=self.critic_lr, weight_decay=self.weight_decay, grad_clip_norm=self.grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None
