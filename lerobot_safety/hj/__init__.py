"""Latent Hamilton-Jacobi safety filter: safety critic + fallback actor trained by DDPG in imagination.

World-model agnostic: the world model enters only as :class:`LatentDynamics` (``step_fn``,
``margin_fn`` on flat latents ``[B, D]``) plus start latents. Modules: :mod:`~lerobot_safety.hj.config`
(hyper-parameters), :mod:`~lerobot_safety.hj.losses` (the discounted safety Bellman equation: margin at
``z``, truncation at the horizon), :mod:`~lerobot_safety.hj.replay`, :mod:`~lerobot_safety.hj.trainer`
(stand-alone DDPG loop), :mod:`~lerobot_safety.hj.checkpoint` (safetensors files) and
:mod:`~lerobot_safety.hj.filter` (the least-restrictive, fail-closed filtering rule).
"""

from lerobot_safety.hj.analytic import DoubleIntegratorWall
from lerobot_safety.hj.checkpoint import load_hj_networks, save_hj_networks
from lerobot_safety.hj.config import HJConfig, HJValueParams
from lerobot_safety.hj.dynamics import LatentDynamics, StartStates
from lerobot_safety.hj.filter import FilterDecision, HJSafetyFilter, Reason, least_restrictive_filter
from lerobot_safety.hj.losses import hj_actor_loss, hj_critic_loss, hj_ddpg_loss, hj_target, margin_reward
from lerobot_safety.hj.networks import FallbackActor, HJNetworks, SafetyCritic, build_mlp, polyak_update
from lerobot_safety.hj.replay import ReplayBuffer, Transitions
from lerobot_safety.hj.trainer import HJTrainer

__all__ = [
    "DoubleIntegratorWall",
    "FallbackActor",
    "FilterDecision",
    "HJConfig",
    "HJNetworks",
    "HJSafetyFilter",
    "HJTrainer",
    "HJValueParams",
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
