"""Hyper-parameters of the latent HJ safety value and its DDPG training (no torch dependency)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

__all__ = ["HJConfig", "HJValueParams"]


@dataclass
class HJValueParams:
    """Hyper-parameters of the HJ safety value and its DDPG updates, shared by every trainer of it.

    Declared once, here: :class:`HJConfig` (the stand-alone :class:`~lerobot_safety.hj.trainer.HJTrainer`)
    and the ``hj_filter`` policy config (``lerobot-train``, as ``--policy.<field>``) both inherit them.
    Defaults: the paper profile of METHOD.md ("Safe control"). Meanings: see :class:`HJConfig`.
    """

    margin_lambda: float = 0.1  # r = tanh(lambda * l(z))
    gamma: float = 0.9999
    horizon: int = 16
    bootstrap_at_horizon: bool = True  # truncation (bootstrap from Q_target) rather than termination
    critic_hidden_dims: list[int] = field(default_factory=lambda: [512, 512, 512])
    actor_hidden_dims: list[int] = field(default_factory=lambda: [512, 512, 512])
    critic_lr: float = 1e-3
    actor_lr: float = 1e-4
    weight_decay: float = 1e-2
    replay_capacity: int = 40_000
    exploration_std: float = 0.2
    random_action_prob: float = 0.1
    tau: float = 0.005
    # with a world model that has a continuation head: end each imagined rollout where it predicts the env's
    # end of the episode (see hj.losses and HJTrainer.imagine); no effect on a model without one
    stop_at_episode_end: bool = True

    def value_params(self) -> dict[str, Any]:
        """The fields of :class:`HJValueParams` of this config."""
        return {f.name: getattr(self, f.name) for f in fields(HJValueParams)}

    def value_param_checks(self, batch_size: int) -> dict[str, bool]:
        """``{condition: holds}`` for these fields (``batch_size``: replayed transitions per update)."""
        return {
            "margin_lambda > 0": self.margin_lambda > 0,
            "0 < gamma < 1": 0.0 < self.gamma < 1.0,
            "critic_lr > 0 and actor_lr > 0": self.critic_lr > 0 and self.actor_lr > 0,
            "weight_decay >= 0": self.weight_decay >= 0,
            "replay_capacity >= batch_size": self.replay_capacity >= batch_size,
            "horizon >= 1": self.horizon >= 1,
            "exploration_std >= 0": self.exploration_std >= 0,
            "0 <= random_action_prob <= 1": 0.0 <= self.random_action_prob <= 1.0,
            "0 < tau <= 1": 0.0 < self.tau <= 1.0,
        }


@dataclass
class HJConfig(HJValueParams):
    """Hyper-parameters of the latent HJ filter and its DDPG training (defaults: paper profile).

    The fields of :class:`HJValueParams` plus the stand-alone trainer's own (``batch_size``,
    ``num_rollouts``, ``updates_per_iteration``, ``iterations``, ``max_grad_norm``, ``eval_every``,
    ``seed``, ``device``); the hidden dims are stored as tuples.

    Attributes:
        margin_lambda: ``lambda`` in ``r = tanh(lambda * l(z))`` (paper 0.1).
        gamma: discount of the safety Bellman equation *per imagined step*, i.e. per world-model step
            (``frame_skip`` env steps; paper 0.9999; use 0.95-0.99 on tiny systems): the discount of a
            per-env-step ``gamma_env`` is ``gamma = gamma_env ** frame_skip``.
        critic_hidden_dims, actor_hidden_dims: MLP widths (paper ``[512, 512, 512]``).
        critic_lr, actor_lr: AdamW learning rates (paper 1e-3 and 1e-4).
        weight_decay: AdamW weight decay (torch's default 1e-2).
        replay_capacity: ring buffer size in transitions (paper 40k).
        batch_size: transitions per update (paper 512).
        horizon: imagined world-model steps per rollout (paper at most 16), ``horizon * frame_skip`` env steps.
        num_rollouts: parallel imagined rollouts per iteration (hundreds).
        updates_per_iteration: DDPG updates after each imagination batch.
        iterations: default number of iterations of :meth:`HJTrainer.train` (paper: 600k gradient
            updates, i.e. 75k iterations of 8 updates).
        exploration_std: Gaussian action noise, in units of the half action range ``(high - low) / 2``.
        random_action_prob: per step and rollout, probability of a uniformly random action instead
            (coverage of the actions a nominal policy may propose, which the filter must evaluate).
        tau: Polyak coefficient of the target networks.
        bootstrap_at_horizon: truncation (``True``, default) or termination at the horizon, see module doc.
        stop_at_episode_end: if the world model has a continuation head, a rollout ends at the first step
            it predicts to end the episode (continuation probability < 0.5, e.g. leaving the valid state space):
            that transition is terminal (absorbing, target ``r(z)``) and the rollout's later steps are dropped.
        max_grad_norm: optional gradient-norm clipping for both networks (``None``: off).
        eval_every: iterations between calls of the validation score (if one is given).
        seed: seeds network initialisation, start-state sampling, exploration, replay sampling and the
            global RNG around the world-model steps (stochastic priors).
        device: torch device for networks, replay buffer and imagination.

    METHOD.md gives lambda, gamma, widths, learning rates, AdamW, replay size, batch and horizon; the
    exploration, ``tau``, ``num_rollouts``, ``updates_per_iteration`` and weight decay are our choices.
    """

    batch_size: int = 512
    num_rollouts: int = 256
    updates_per_iteration: int = 8
    iterations: int = 75_000
    max_grad_norm: float | None = None
    eval_every: int = 500
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.critic_hidden_dims = tuple(int(h) for h in self.critic_hidden_dims)
        self.actor_hidden_dims = tuple(int(h) for h in self.actor_hidden_dims)
        checks = {
            **self.value_param_checks(self.batch_size),
            "batch_size >= 1": self.batch_size >= 1,
            "num_rollouts >= 1": self.num_rollouts >= 1,
            "updates_per_iteration >= 0": self.updates_per_iteration >= 0,
            "iterations >= 0": self.iterations >= 0,
            "max_grad_norm is None or > 0": self.max_grad_norm is None or self.max_grad_norm > 0,
            "eval_every >= 1": self.eval_every >= 1,
        }
        failed = [name for name, ok in checks.items() if not ok]
        if failed:
            raise ValueError(f"invalid HJConfig: {', '.join(failed)} (got {self})")

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HJConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown HJConfig keys: {unknown}")
        return cls(**data)
