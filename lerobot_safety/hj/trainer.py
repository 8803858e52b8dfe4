r"""The DDPG training loop of the latent HJ filter in world-model imagination (run by tests and benchmarks).

The Bellman equation and its loss are in :mod:`lerobot_safety.hj.losses`; the ``hj_filter`` policy
trains the same losses inside ``lerobot-train`` instead.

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
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from lerobot_safety.checkpoints import load_state_dict_strict, write_weights_manifest
from lerobot_safety.hj.checkpoint import read_hj_checkpoint, save_hj_networks
from lerobot_safety.hj.config import HJConfig
from lerobot_safety.hj.dynamics import LatentDynamics, StartStates
from lerobot_safety.hj.filter import HJSafetyFilter
from lerobot_safety.hj.losses import hj_actor_loss, hj_critic_loss, margin_reward
from lerobot_safety.hj.networks import HJNetworks
from lerobot_safety.hj.replay import ReplayBuffer, Transitions

__all__ = ["HJTrainer", "ValidationFn"]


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
    @property
    def stops_at_episode_ends(self) -> bool:
        """Whether :meth:`imagine` ends rollouts at predicted episode ends (``stop_at_episode_end`` and a
        ``continue_fn``)."""
        return self.config.stop_at_episode_end and self.dynamics.continue_fn is not None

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

        With ``config.stop_at_episode_end`` and a ``continue_fn``, a rollout's first step with continuation
        probability below 0.5 is kept as a ``terminal`` transition and its later steps are left out (they
        imagine past the end of an episode, where the data end).
        """
        h = self.config.horizon
        rng_seed = int(torch.randint(2**62, (1,), generator=self.generator, device=self.device).item())
        devices: list[int] = []
        if self.device.type == "cuda":
            devices = [self.device.index if self.device.index is not None else torch.cuda.current_device()]
        chunks: list[Transitions] = []
        ends = self.stops_at_episode_ends
        kept: list[Tensor] = []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(rng_seed)
            z = start.to(self.device, torch.float32)
            r = self._margin_reward(z)
            alive = torch.ones_like(r, dtype=torch.bool)
            for t in range(h):
                a = self.explore(self.networks.actor(z))
                z_next = self.dynamics.step(z, a).to(self.device, torch.float32)
                r_next = self._margin_reward(z_next)
                done = torch.full_like(r, t == h - 1, dtype=torch.bool)
                ended = torch.zeros_like(done)
                if ends:
                    ended = self.dynamics.continuation(z_next).to(self.device) < 0.5
                    kept.append(alive)
                    alive = alive & ~ended
                chunks.append(Transitions(z, a, z_next, r, r_next, done, ended))
                z, r = z_next, r_next
        batch = Transitions(*(torch.cat(parts) for parts in zip(*chunks, strict=True)))
        if ends:
            keep = torch.cat(kept)
            if not keep.all():
                batch = batch.index(keep)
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
            "imagined_episode_ends": float(batch.terminal.sum().item()) if batch.terminal is not None else 0.0,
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
        state, _ = read_hj_checkpoint(path)
        load_state_dict_strict(self.networks, state, f"HJ checkpoint {path}")

    def make_filter(self, eps: float = 0.3, safe_default: Tensor | None = None) -> HJSafetyFilter:
        """An :class:`~lerobot_safety.hj.filter.HJSafetyFilter` on a deep copy of the online networks."""
        return HJSafetyFilter(copy.deepcopy(self.networks).eval(), eps=eps, safe_default=safe_default)
