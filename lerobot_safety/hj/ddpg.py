r"""DDPG in world-model imagination for the discounted latent Hamilton-Jacobi (HJ) safety value.

Safety value
------------
With the margin ``r(z) = tanh(lambda * l(z))`` (``l < 0`` iff unsafe, so ``r`` in ``(-1, 1)`` keeps the
sign of ``l``), the undiscounted HJ safety (avoid) value of a state is the best achievable worst margin
along the future trajectory, ``V(z_0) = max_pi min_{t >= 0} r(z_t)``, which satisfies
``V(z) = min{ r(z), max_a V(f(z, a)) }``. We learn the *discounted* safety Bellman equation of
Fisac et al. (2019), in its state-action form:

.. math::

    Q(z, a) = (1 - \gamma)\, r(z) + \gamma \min\Big( r(z),\ \max_{a'} Q(z', a') \Big), \qquad z' = f(z, a),

where ``max_a' Q(z', a')`` is approximated by the target networks, ``Q_target(z', pi_target(z'))``
(DDPG). ``Q`` converges to the undiscounted value as ``gamma -> 1``; the paper uses ``gamma = 0.9999``,
tests on small analytic systems use ``0.99`` for speed. For ``gamma < 1`` the set ``{V >= 0}``,
``V(z) = Q(z, pi(z))``, *over*-approximates the viability kernel (a trajectory that stays safe has all
``r >= 0``, hence a non-negative discounted value, but a doomed state whose failure lies many steps
ahead can also have ``V > 0``, e.g. a fast approach to a wall with ``gamma = 0.95``). Hence ``gamma``
close to 1 relative to the time to failure, and deployment with ``eps > 0``.
The start states must also cover the states the *filtered closed loop* visits (e.g. the speeds a
nominal policy reaches), since the critic is only trained where imagination goes.

Margin at z, not z'
-------------------
A transition ``(z, a, z')`` is backed up with the margin **of its start state** ``r(z)``: ``Q(z, a)`` is
the value of the trajectory ``z, z', z'', ...`` *including* ``z``, exactly the HJ recursion above.
The action therefore only influences ``Q`` through ``z'``, and ``Q(z, a) <= r(z)`` exactly (the target is
a convex combination of ``r(z)`` and ``min(r(z), .)``), so an already-unsafe ``z`` has ``Q < 0`` whatever
the action. ``r(z')`` is
stored as well (it is the margin of the next transition's start state) and used only by the optional
terminal treatment of the horizon below and for diagnostics.

Horizon: truncation, not termination
------------------------------------
Imagined rollouts are cut after ``horizon`` steps (paper: 16) only because the world model's
open-loop predictions degrade; the system itself goes on. By default (``bootstrap_at_horizon=True``)
the last transition of a rollout is therefore backed up like every other one, from
``Q_target(z', pi_target(z'))``; the ``done`` flag stored in the replay buffer marks it but does not
stop the bootstrap. With ``bootstrap_at_horizon=False`` the horizon is treated as termination into an
absorbing state whose value is its own margin, i.e. the target of a ``done`` transition becomes
``(1 - gamma) r(z) + gamma min(r(z), r(z'))`` (the fixed point of the recursion when ``z'`` never
changes); this is a more myopic, finite-horizon variant. Reaching failure never terminates a
rollout either: the ``min`` already propagates negative margins, and continuing lets the critic learn
how deep into failure each action leads.

Training loop
-------------
Each *iteration* (i) samples ``num_rollouts`` start states, (ii) imagines them forward for
``horizon`` steps in one batched tensor rollout under the online actor with exploration (Gaussian
noise of std ``exploration_std`` in units of the half action range, clipped to the box, and with
probability ``random_action_prob`` a uniformly random action), (iii) writes the
``num_rollouts * horizon`` transitions into an on-device ring buffer and (iv) performs
``updates_per_iteration`` DDPG updates, each a critic step, an actor step and a Polyak update
``theta_target <- (1 - tau) theta_target + tau theta`` (updates start once the buffer holds a batch).
The paper's "600k iterations" are gradient updates, i.e. ``iterations * updates_per_iteration`` here.

Gradient separation: the critic loss uses buffer actions and targets computed under
``torch.no_grad()`` with the target networks, so it never reaches the actor; the actor loss
``-mean Q(z, pi(z))`` is built with the critic's parameters frozen (``requires_grad=False``), so its
gradient flows *through* the critic into the actor but never accumulates in the critic.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from lerobot_safety.checkpoints import (
    CheckpointMismatchError,
    load_safetensors,
    load_state_dict_strict,
    write_weights_manifest,
)
from lerobot_safety.hj.dynamics import LatentDynamics, StartStates
from lerobot_safety.hj.filter import HJSafetyFilter
from lerobot_safety.hj.networks import HJNetworks

__all__ = [
    "HJConfig",
    "HJTrainer",
    "ReplayBuffer",
    "Transitions",
    "hj_actor_loss",
    "hj_critic_loss",
    "hj_ddpg_loss",
    "hj_target",
    "load_hj_networks",
    "margin_reward",
    "save_hj_networks",
]

CHECKPOINT_FORMAT = "lerobot_safety.hj/1"


@dataclass
class HJConfig:
    """Hyper-parameters of the latent HJ filter and its DDPG training (defaults: paper profile).

    Attributes:
        margin_lambda: ``lambda`` in ``r = tanh(lambda * l(z))`` (paper 0.1).
        gamma: discount of the safety Bellman equation (paper 0.9999; use 0.95-0.99 on tiny systems).
        critic_hidden_dims, actor_hidden_dims: MLP widths (paper ``[512, 512, 512]``).
        critic_lr, actor_lr: AdamW learning rates (paper 1e-3 and 1e-4).
        weight_decay: AdamW weight decay (torch's default 1e-2).
        replay_capacity: ring buffer size in transitions (paper 40k).
        batch_size: transitions per update (paper 512).
        horizon: imagined steps per rollout (paper at most 16).
        num_rollouts: parallel imagined rollouts per iteration (hundreds).
        updates_per_iteration: DDPG updates after each imagination batch.
        iterations: default number of iterations of :meth:`HJTrainer.train` (paper: 600k gradient
            updates, i.e. 75k iterations of 8 updates).
        exploration_std: Gaussian action noise, in units of the half action range ``(high - low) / 2``.
        random_action_prob: per step and rollout, probability of a uniformly random action instead
            (coverage of the actions a nominal policy may propose, which the filter must evaluate).
        tau: Polyak coefficient of the target networks.
        bootstrap_at_horizon: truncation (``True``, default) or termination at the horizon, see module doc.
        max_grad_norm: optional gradient-norm clipping for both networks (``None``: off).
        eval_every: iterations between calls of the validation score (if one is given).
        seed: seeds network initialisation, start-state sampling, exploration, replay sampling and the
            global RNG around the world-model steps (stochastic priors).
        device: torch device for networks, replay buffer and imagination.

    METHOD.md gives lambda, gamma, widths, learning rates, AdamW, replay size, batch and horizon; the
    exploration, ``tau``, ``num_rollouts``, ``updates_per_iteration`` and weight decay are our choices.
    """

    margin_lambda: float = 0.1
    gamma: float = 0.9999
    critic_hidden_dims: tuple[int, ...] = (512, 512, 512)
    actor_hidden_dims: tuple[int, ...] = (512, 512, 512)
    critic_lr: float = 1e-3
    actor_lr: float = 1e-4
    weight_decay: float = 1e-2
    replay_capacity: int = 40_000
    batch_size: int = 512
    horizon: int = 16
    num_rollouts: int = 256
    updates_per_iteration: int = 8
    iterations: int = 75_000
    exploration_std: float = 0.2
    random_action_prob: float = 0.1
    tau: float = 0.005
    bootstrap_at_horizon: bool = True
    max_grad_norm: float | None = None
    eval_every: int = 500
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        self.critic_hidden_dims = tuple(int(h) for h in self.critic_hidden_dims)
        self.actor_hidden_dims = tuple(int(h) for h in self.actor_hidden_dims)
        checks = {
            "margin_lambda > 0": self.margin_lambda > 0,
            "0 < gamma < 1": 0.0 < self.gamma < 1.0,
            "critic_lr > 0 and actor_lr > 0": self.critic_lr > 0 and self.actor_lr > 0,
            "weight_decay >= 0": self.weight_decay >= 0,
            "batch_size >= 1": self.batch_size >= 1,
            "replay_capacity >= batch_size": self.replay_capacity >= self.batch_size,
            "horizon >= 1": self.horizon >= 1,
            "num_rollouts >= 1": self.num_rollouts >= 1,
            "updates_per_iteration >= 0": self.updates_per_iteration >= 0,
            "iterations >= 0": self.iterations >= 0,
            "exploration_std >= 0": self.exploration_std >= 0,
            "0 <= random_action_prob <= 1": 0.0 <= self.random_action_prob <= 1.0,
            "0 < tau <= 1": 0.0 < self.tau <= 1.0,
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


def margin_reward(margin: Tensor, margin_lambda: float) -> Tensor:
    """``r = tanh(lambda * l)``: bounded in ``(-1, 1)``, same sign as the margin ``l``."""
    return torch.tanh(margin_lambda * margin)


class Transitions(NamedTuple):
    """A batch of imagined transitions (all leading dims ``[M]``).

    ``r = r(z)`` is the margin reward of the start state (the one the backup uses), ``r_next = r(z')``,
    ``done`` is ``True`` for the last transition of an imagined rollout (the horizon).
    """

    z: Tensor
    a: Tensor
    z_next: Tensor
    r: Tensor
    r_next: Tensor
    done: Tensor

    @property
    def num_transitions(self) -> int:
        """``M`` (``len()`` of a NamedTuple is its number of fields, so it is not overridden)."""
        return int(self.z.shape[0])

    def index(self, idx: Tensor) -> Transitions:
        return Transitions(*(t[idx] for t in self))


class ReplayBuffer:
    """Fixed-capacity ring buffer of :class:`Transitions` stored as preallocated tensors on ``device``."""

    def __init__(self, capacity: int, latent_dim: int, action_dim: int, device: torch.device | str = "cpu"):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1; got {capacity}")
        self.capacity = int(capacity)
        self.device = torch.device(device)
        kw = {"device": self.device}
        self._data = Transitions(
            z=torch.zeros(capacity, latent_dim, **kw),
            a=torch.zeros(capacity, action_dim, **kw),
            z_next=torch.zeros(capacity, latent_dim, **kw),
            r=torch.zeros(capacity, **kw),
            r_next=torch.zeros(capacity, **kw),
            done=torch.zeros(capacity, dtype=torch.bool, **kw),
        )
        self._ptr = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, batch: Transitions) -> None:
        """Append ``M`` transitions over the oldest ones (only the newest ``capacity`` if ``M`` is more)."""
        m = batch.num_transitions
        if m == 0:
            return
        if m > self.capacity:
            batch = batch.index(torch.arange(m - self.capacity, m, device=batch.z.device))
            m = self.capacity
        idx = (self._ptr + torch.arange(m, device=self.device)) % self.capacity
        for store, values in zip(self._data, batch, strict=True):
            store[idx] = values.to(device=self.device, dtype=store.dtype)
        self._ptr = (self._ptr + m) % self.capacity
        self._size = min(self._size + m, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Transitions:
        """Uniformly sample ``batch_size`` stored transitions with replacement."""
        if self._size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = torch.randint(self._size, (batch_size,), generator=generator, device=self.device)
        return self._data.index(idx)


def hj_target(
    r: Tensor, next_value: Tensor, gamma: float, done: Tensor | None = None, r_next: Tensor | None = None
) -> Tensor:
    """Discounted safety backup ``y = (1 - gamma) r(z) + gamma min(r(z), V(z'))``.

    ``next_value`` is ``V(z') = Q_target(z', pi_target(z'))``. If ``done`` and ``r_next`` are given
    (termination at the horizon), ``V(z')`` is replaced by ``r(z')`` where ``done``.
    """
    if done is not None:
        if r_next is None:
            raise ValueError("hj_target: r_next is required when done is given")
        next_value = torch.where(done, r_next, next_value)
    return (1.0 - gamma) * r + gamma * torch.minimum(r, next_value)


@contextmanager
def _frozen(module: nn.Module) -> Iterator[None]:
    """Temporarily set ``requires_grad=False`` on all parameters (graphs built inside never reach them)."""
    flags = [p.requires_grad for p in module.parameters()]
    module.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags, strict=True):
            p.requires_grad_(flag)


def hj_critic_loss(
    nets: HJNetworks, batch: Transitions, gamma: float, bootstrap_at_horizon: bool = True
) -> tuple[Tensor, dict[str, Tensor]]:
    """MSE between ``Q(z, a)`` and the no-grad target :func:`hj_target` from the target networks.

    Returns the loss and detached metrics ``mean_q``, ``frac_q_neg`` (fraction of ``Q < 0``) and
    ``mean_target``. Only the online critic receives gradients.
    """
    with torch.no_grad():
        next_value = nets.critic_target(batch.z_next, nets.actor_target(batch.z_next))
        if bootstrap_at_horizon:
            target = hj_target(batch.r, next_value, gamma)
        else:
            target = hj_target(batch.r, next_value, gamma, done=batch.done, r_next=batch.r_next)
    q = nets.critic(batch.z, batch.a)
    loss = F.mse_loss(q, target)
    q_d = q.detach()
    metrics = {"mean_q": q_d.mean(), "frac_q_neg": (q_d < 0).float().mean(), "mean_target": target.mean()}
    return loss, metrics


def hj_actor_loss(nets: HJNetworks, z: Tensor) -> Tensor:
    """``-mean_z Q(z, pi(z))`` with the critic frozen: gradients reach the actor only."""
    with _frozen(nets.critic):
        return -nets.critic(z, nets.actor(z)).mean()


def hj_ddpg_loss(
    nets: HJNetworks, batch: Transitions, gamma: float, bootstrap_at_horizon: bool = True
) -> tuple[Tensor, dict[str, Tensor]]:
    """``critic_loss + actor_loss`` for a single backward pass and a single optimiser.

    Because the actor loss is built with the critic frozen and the critic loss never touches the
    actor, the summed loss gives the critic exactly the gradient of its own loss and the actor
    exactly the gradient of its own loss. This fits training loops with one optimiser and one
    ``loss.backward()`` per step (e.g. LeRobot's ``lerobot-train``): use two parameter groups with the
    critic and actor learning rates, and call :meth:`HJNetworks.update_targets` after each step.
    """
    critic_loss, metrics = hj_critic_loss(nets, batch, gamma, bootstrap_at_horizon)
    actor_loss = hj_actor_loss(nets, batch.z)
    metrics = {**metrics, "critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach()}
    return critic_loss + actor_loss, metrics


def _step(
    optimizer: torch.optim.Optimizer, loss: Tensor, params: Sequence[Tensor], max_norm: float | None
) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if max_norm is not None:
        nn.utils.clip_grad_norm_(params, max_norm)
    optimizer.step()


ValidationFn = Callable[[HJNetworks], float]


class HJTrainer:
    """Trains :class:`HJNetworks` by DDPG in the imagination of a frozen latent world model.

    Args:
        dynamics: the world model as :class:`LatentDynamics` (``step_fn``, ``margin_fn``, bounds).
        start_states: ``[N, D]`` tensor of start latents (sampled uniformly with replacement) or a
            callable ``sample_start(batch_size) -> [B, D]`` (then responsible for its own seeding).
        config: :class:`HJConfig`.
        networks: optional pre-built networks (e.g. owned by a LeRobot policy); created from the
            config, under ``config.seed``, if omitted.

    Typical use::

        trainer = HJTrainer(dynamics, start_latents, HJConfig(...))
        history = trainer.train(validation_fn=score)   # tqdm over iterations
        trainer.restore_best(); trainer.save("hj.safetensors")
        shield = trainer.make_filter(eps=0.3)
    """

    def __init__(
        self,
        dynamics: LatentDynamics,
        start_states: StartStates,
        config: HJConfig | None = None,
        networks: HJNetworks | None = None,
    ):
        self.config = config if config is not None else HJConfig()
        self.dynamics = dynamics
        self.device = torch.device(self.config.device)
        cfg = self.config
        if isinstance(start_states, Tensor):
            shape = tuple(start_states.shape)
            if len(shape) != 2 or shape[1] != dynamics.latent_dim or shape[0] == 0:
                raise ValueError(f"start_states must have shape [N>0, {dynamics.latent_dim}]; got {shape}")
            if not torch.isfinite(start_states).all():
                raise ValueError("start_states contains non-finite values")
            start_states = start_states.detach().to(self.device, torch.float32)
        elif not callable(start_states):
            raise TypeError("start_states must be a [N, D] tensor or a callable sample_start(batch_size)")
        self.start_states = start_states

        if networks is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.seed)
                networks = HJNetworks(
                    dynamics.latent_dim,
                    dynamics.action_dim,
                    cfg.critic_hidden_dims,
                    cfg.actor_hidden_dims,
                    dynamics.action_low,
                    dynamics.action_high,
                )
        elif networks.latent_dim != dynamics.latent_dim or networks.action_dim != dynamics.action_dim:
            raise ValueError(
                f"networks are for (D={networks.latent_dim}, A={networks.action_dim}), dynamics for "
                f"(D={dynamics.latent_dim}, A={dynamics.action_dim})"
            )
        elif not (
            torch.equal(networks.action_low.detach().cpu(), dynamics.action_low)
            and torch.equal(networks.action_high.detach().cpu(), dynamics.action_high)
        ):
            raise ValueError("the networks' action bounds differ from the dynamics' action bounds")
        self.networks = networks.to(self.device)
        self.critic_optimizer = torch.optim.AdamW(
            self.networks.critic.parameters(), lr=cfg.critic_lr, weight_decay=cfg.weight_decay, foreach=True
        )
        self.actor_optimizer = torch.optim.AdamW(
            self.networks.actor.parameters(), lr=cfg.actor_lr, weight_decay=cfg.weight_decay, foreach=True
        )
        self.buffer = ReplayBuffer(cfg.replay_capacity, dynamics.latent_dim, dynamics.action_dim, self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.iteration = 0
        self.num_updates = 0
        self.history: dict[str, list[float]] = {}
        self.best_score: float | None = None
        self.best_iteration: int | None = None
        self.best_state: dict[str, Tensor] | None = None

    # ----------------------------------------------------------------------------------- imagination
    def sample_start(self, batch_size: int) -> Tensor:
        """``[batch_size, D]`` start latents (uniform with replacement from the tensor, or the callable)."""
        if isinstance(self.start_states, Tensor):
            idx = torch.randint(
                self.start_states.shape[0], (batch_size,), generator=self.generator, device=self.device
            )
            return self.start_states[idx]
        z = self.start_states(batch_size)
        if not isinstance(z, Tensor) or z.shape != (batch_size, self.dynamics.latent_dim):
            shape = tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__
            expected = f"[{batch_size}, {self.dynamics.latent_dim}]"
            raise ValueError(f"sample_start must return {expected}; got {shape}")
        return z.detach().to(self.device, torch.float32)

    def explore(self, action: Tensor) -> Tensor:
        """Clipped Gaussian noise around the actor; uniform actions w.p. ``random_action_prob``."""
        cfg = self.config
        low, high = self.networks.action_low, self.networks.action_high
        half = 0.5 * (high - low)
        if cfg.exploration_std > 0:
            noise = torch.randn(action.shape, generator=self.generator, device=self.device)
            action = action + cfg.exploration_std * half * noise
        if cfg.random_action_prob > 0:
            unit = torch.rand(action.shape, generator=self.generator, device=self.device)
            uniform = low + (high - low) * unit
            pick = torch.rand(action.shape[0], 1, generator=self.generator, device=self.device)
            action = torch.where(pick < cfg.random_action_prob, uniform, action)
        return torch.maximum(torch.minimum(action, high), low)

    def _margin_reward(self, z: Tensor) -> Tensor:
        margin = self.dynamics.margin(z).to(self.device, torch.float32)
        return margin_reward(margin, self.config.margin_lambda)

    @torch.no_grad()
    def imagine(self, start: Tensor) -> tuple[Transitions, int]:
        """Roll ``start`` ``[N, D]`` forward ``horizon`` steps at once under the exploring online actor.

        Returns the ``N * horizon`` transitions (time-major) whose values are all finite and the number
        of dropped non-finite ones. The margin is evaluated once per imagined state (``horizon + 1``
        calls of ``margin_fn``). The world model's steps run with the global torch RNG seeded from
        the trainer's generator, so stochastic priors are reproducible under ``config.seed``.
        """
        h = self.config.horizon
        rng_seed = int(torch.randint(2**62, (1,), generator=self.generator, device=self.device).item())
        devices: list[int] = []
        if self.device.type == "cuda":
            devices = [self.device.index if self.device.index is not None else torch.cuda.current_device()]
        chunks: list[Transitions] = []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(rng_seed)
            z = start.to(self.device, torch.float32)
            r = self._margin_reward(z)
            for t in range(h):
                a = self.explore(self.networks.actor(z))
                z_next = self.dynamics.step(z, a).to(self.device, torch.float32)
                r_next = self._margin_reward(z_next)
                done = torch.full_like(r, t == h - 1, dtype=torch.bool)
                chunks.append(Transitions(z, a, z_next, r, r_next, done))
                z, r = z_next, r_next
        batch = Transitions(*(torch.cat(parts) for parts in zip(*chunks, strict=True)))
        finite = (
            torch.isfinite(batch.z).all(-1)
            & torch.isfinite(batch.z_next).all(-1)
            & torch.isfinite(batch.r)
            & torch.isfinite(batch.r_next)
        )
        dropped = int((~finite).sum().item())
        if dropped:
            batch = batch.index(finite)
        return batch, dropped

    def collect(self) -> dict[str, float]:
        """Imagine ``num_rollouts`` rollouts from fresh start states and store them in the replay buffer."""
        batch, dropped = self.imagine(self.sample_start(self.config.num_rollouts))
        self.buffer.add(batch)
        frac_unsafe = float((batch.r < 0).float().mean().item()) if batch.num_transitions else float("nan")
        return {
            "imagined": float(batch.num_transitions),
            "dropped_nonfinite": float(dropped),
            "frac_imagined_unsafe": frac_unsafe,
        }

    # ---------------------------------------------------------------------------------------- updates
    def critic_update(self, batch: Transitions) -> tuple[Tensor, dict[str, Tensor]]:
        """One AdamW step of the critic on ``batch`` (the actor is untouched)."""
        cfg = self.config
        loss, metrics = hj_critic_loss(self.networks, batch, cfg.gamma, cfg.bootstrap_at_horizon)
        _step(self.critic_optimizer, loss, list(self.networks.critic.parameters()), cfg.max_grad_norm)
        return loss.detach(), metrics

    def actor_update(self, z: Tensor) -> Tensor:
        """One AdamW step of the actor maximising ``Q(z, pi(z))`` (the critic is untouched)."""
        loss = hj_actor_loss(self.networks, z)
        _step(self.actor_optimizer, loss, list(self.networks.actor.parameters()), self.config.max_grad_norm)
        return loss.detach()

    def update(self) -> dict[str, Tensor]:
        """One DDPG update: sample a batch, critic step, actor step, Polyak-update both targets."""
        batch = self.buffer.sample(self.config.batch_size, self.generator)
        critic_loss, metrics = self.critic_update(batch)
        actor_loss = self.actor_update(batch.z)
        self.networks.update_targets(self.config.tau)
        self.num_updates += 1
        return {"critic_loss": critic_loss, "actor_loss": actor_loss, **metrics}

    def train_iteration(self) -> dict[str, float]:
        """Imagination batch + ``updates_per_iteration`` updates; returns the iteration's mean metrics."""
        self.networks.train()
        record: dict[str, float] = self.collect()
        if len(self.buffer) >= self.config.batch_size and self.config.updates_per_iteration > 0:
            sums: dict[str, Tensor] = {}
            for _ in range(self.config.updates_per_iteration):
                for key, value in self.update().items():
                    sums[key] = sums.get(key, 0.0) + value
            n = self.config.updates_per_iteration
            record.update({key: float(value.item()) / n for key, value in sums.items()})
        self.iteration += 1
        record["iteration"] = float(self.iteration)
        record["buffer_size"] = float(len(self.buffer))
        return record

    def _log(self, record: dict[str, float]) -> None:
        for key, value in record.items():
            self.history.setdefault(key, []).append(value)

    def train(
        self,
        iterations: int | None = None,
        validation_fn: ValidationFn | None = None,
        progress: bool = True,
        restore_best: bool = False,
    ) -> dict[str, list[float]]:
        """Run ``iterations`` (default ``config.iterations``) training iterations.

        Every ``config.eval_every`` iterations and after the last one, ``validation_fn(networks)``
        (higher is better; called under ``torch.no_grad()`` in eval mode) scores the networks; the best
        state dict is kept in :attr:`best_state` (and restored at the end if ``restore_best``).
        Returns :attr:`history`, a dict of per-iteration metric lists (``critic_loss``, ``actor_loss``,
        ``mean_q``, ``frac_q_neg``, ``mean_target``, ... and ``val_iteration``/``val_score``).
        """
        n = self.config.iterations if iterations is None else int(iterations)
        bar = tqdm(range(n), desc="HJ DDPG", disable=not progress, dynamic_ncols=True)
        for i in bar:
            record = self.train_iteration()
            self._log(record)
            if "critic_loss" in record:
                bar.set_postfix(
                    critic_loss=f"{record['critic_loss']:.3e}", frac_q_neg=f"{record['frac_q_neg']:.2f}"
                )
            if validation_fn is not None and ((i + 1) % self.config.eval_every == 0 or i == n - 1):
                self.validate(validation_fn)
        bar.close()
        if restore_best and self.best_state is not None:
            self.restore_best()
        return self.history

    def validate(self, validation_fn: ValidationFn) -> float:
        """Score the current networks; keep a copy of the state dict if it is the best so far."""
        self.networks.eval()
        with torch.no_grad():
            score = float(validation_fn(self.networks))
        self.networks.train()
        self._log({"val_iteration": float(self.iteration), "val_score": score})
        if math.isfinite(score) and (self.best_score is None or score > self.best_score):
            self.best_score, self.best_iteration = score, self.iteration
            self.best_state = {k: v.detach().clone() for k, v in self.networks.state_dict().items()}
        return score

    def restore_best(self) -> None:
        """Load the best validated state dict into the networks."""
        if self.best_state is None:
            raise RuntimeError("no validated checkpoint yet: pass validation_fn to train()")
        self.networks.load_state_dict(self.best_state, strict=True)

    # ------------------------------------------------------------------------------------ checkpoints
    def save(self, path: str | Path) -> None:
        """Save the networks (weights + targets + bounds) and the config to a safetensors file, with its
        sha256 in the ``weights_manifest.json`` beside it."""
        save_hj_networks(self.networks, path, self.config)
        write_weights_manifest(Path(path).parent, [Path(path).name])

    def load(self, path: str | Path) -> None:
        """Strictly load network weights saved by :meth:`save` (missing/unexpected keys raise)."""
        state, _ = _read_checkpoint(path)
        load_state_dict_strict(self.networks, state, f"HJ checkpoint {path}")

    def make_filter(self, eps: float = 0.3, safe_default: Tensor | None = None) -> HJSafetyFilter:
        """An :class:`~lerobot_safety.hj.filter.HJSafetyFilter` on a deep copy of the online networks."""
        return HJSafetyFilter(copy.deepcopy(self.networks).eval(), eps=eps, safe_default=safe_default)


# ------------------------------------------------------------------------------------------ checkpoints
def save_hj_networks(nets: HJNetworks, path: str | Path, config: HJConfig | None = None) -> None:
    """Write ``nets.state_dict()`` with metadata (format, dims, widths, config) via ``safetensors``."""
    from safetensors.torch import save_file

    hidden = {
        "critic_hidden_dims": [m.out_features for m in nets.critic.net if isinstance(m, nn.Linear)][:-1],
        "actor_hidden_dims": [m.out_features for m in nets.actor.net if isinstance(m, nn.Linear)][:-1],
    }
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "latent_dim": str(nets.latent_dim),
        "action_dim": str(nets.action_dim),
        "architecture": json.dumps(hidden),
        "config": json.dumps(config.to_dict() if config is not None else None),
    }
    state = {k: v.detach().cpu().contiguous() for k, v in nets.state_dict().items()}
    save_file(state, str(path), metadata=metadata)


def _read_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    """Tensors and metadata of an HJ file; verified against its manifest entry when one is beside it."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"HJ checkpoint not found: {path}")
    state = load_safetensors(path, required=False)
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except SafetensorError as err:
        raise CheckpointMismatchError(f"{path} cannot be read as safetensors: {err}") from err
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not an HJ checkpoint (format={metadata.get('format')!r})")
    return state, metadata


def load_hj_networks(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[HJNetworks, HJConfig | None]:
    """Rebuild :class:`HJNetworks` from a file of :func:`save_hj_networks` and load it strictly."""
    state, metadata = _read_checkpoint(path)
    arch = json.loads(metadata["architecture"])
    nets = HJNetworks(
        int(metadata["latent_dim"]),
        int(metadata["action_dim"]),
        arch["critic_hidden_dims"],
        arch["actor_hidden_dims"],
    )
    load_state_dict_strict(nets, state, f"HJ checkpoint {path}")  # also restores the action bounds (buffers)
    config_dict = json.loads(metadata.get("config", "null"))
    config = HJConfig.from_dict(config_dict) if config_dict is not None else None
    return nets.to(device).eval(), config
