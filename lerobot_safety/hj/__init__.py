"""Latent Hamilton-Jacobi safety filter: safety critic + fallback actor trained by DDPG in imagination.

World-model agnostic: the world model enters only as :class:`LatentDynamics` (``step_fn``,
``margin_fn`` on flat latents ``[B, D]``) plus start latents. See :mod:`lerobot_safety.hj.ddpg` for the
discounted safety Bellman equation (margin at ``z``, truncation at the horizon) and
:mod:`lerobot_safety.hj.filter` for the least-restrictive, fail-closed filtering rule.
"""

from lerobot_safety.hj.analytic import DoubleIntegratorWall
from lerobot_safety.hj.ddpg import (
    HJConfig,
    HJTrainer,
    ReplayBuffer,
    Transitions,
    hj_actor_loss,
    hj_critic_loss,
    hj_ddpg_loss,
    hj_target,
    load_hj_networks,
    margin_reward,
    save_hj_networks,
)
from lerobot_safety.hj.dynamics import LatentDynamics, StartStates
from lerobot_safety.hj.filter import FilterDecision, HJSafetyFilter, Reason, least_restrictive_filter
from lerobot_safety.hj.networks import FallbackActor, HJNetworks, SafetyCritic, build_mlp, polyak_update

__all__ = [
    "DoubleIntegratorWall",
    "FallbackActor",
    "FilterDecision",
    "HJConfig",
    "HJNetworks",
    "HJSafetyFilter",
    "HJTrainer",
    "LatentDynamics",
    "Reason",
    "ReplayBuffer",
    "SafetyCritic",
    "StartStates",
    "Transitions",
    "build_mlp",
    "hj_actor_loss",
    "hj_critic_loss",
    "hj_ddpg_loss",
    "hj_target",
    "least_restrictive_filter",
    "load_hj_networks",
    "margin_reward",
    "polyak_update",
    "save_hj_networks",
]
