"""World-model-agnostic description of the latent dynamics the HJ filter is trained in.

The HJ critic never sees observations: it is trained purely in the imagination of a (frozen) latent
world model, given here as plain callables on flat latent feature tensors:

* ``step_fn(z [B, D], a [B, A]) -> z' [B, D]``: one imagined latent step (prior / open-loop step of the
  world model). It is always called under ``torch.no_grad()`` and need not be differentiable; it may be
  stochastic (the trainer seeds the global torch RNG around each imagination call, see
  :meth:`lerobot_safety.hj.trainer.HJTrainer.imagine`).
* ``margin_fn(z [B, D]) -> l(z) [B]``: the failure margin, ``l(z) < 0`` iff ``z`` is unsafe.
* action bounds ``action_low``/``action_high`` ``[A]``: the box the actor's ``tanh`` squashes into. The
  RSSM works in *normalised* action space, hence the default ``[-1, 1]``.
* optionally ``continue_fn(z' [B, D]) -> [B]``: the probability that the episode goes on through the step
  that led to ``z'`` (a world model's continuation head); ``None``: every step goes on.

Start states of imagined rollouts are a tensor ``[N, D]`` of latent states (in the product: filtered
latents of uniformly sampled 5-step dataset segments), sampled uniformly with replacement, or a callable
``sample_start(batch_size) -> [B, D]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["LatentDynamics", "StartStates"]

StepFn = Callable[[Tensor, Tensor], Tensor]
MarginFn = Callable[[Tensor], Tensor]
StartStates = Tensor | Callable[[int], Tensor]


@dataclass
class LatentDynamics:
    """A latent world model seen as a discrete-time control system ``z' = f(z, a)`` with margin ``l(z)``.

    Attributes:
        step_fn: ``(z [B, D], a [B, A]) -> z' [B, D]``.
        margin_fn: ``z [B, D] -> l(z) [B]`` with ``l < 0`` iff unsafe.
        latent_dim: ``D``.
        action_dim: ``A``.
        action_low, action_high: ``[A]`` bounds (default ``-1`` / ``+1``, the normalised action space).
        continue_fn: ``z' [B, D] -> P(the episode goes on) [B]``, or ``None``.
    """

    step_fn: StepFn
    margin_fn: MarginFn
    latent_dim: int
    action_dim: int
    action_low: Tensor | None = field(default=None)
    action_high: Tensor | None = field(default=None)
    continue_fn: MarginFn | None = field(default=None)

    def __post_init__(self) -> None:
        if not callable(self.step_fn) or not callable(self.margin_fn):
            raise TypeError("LatentDynamics: step_fn and margin_fn must be callables")
        if self.continue_fn is not None and not callable(self.continue_fn):
            raise TypeError("LatentDynamics: continue_fn must be a callable or None")
        if int(self.latent_dim) <= 0 or int(self.action_dim) <= 0:
            raise ValueError(
                f"latent_dim and action_dim must be positive; got {self.latent_dim}, {self.action_dim}"
            )
        self.latent_dim = int(self.latent_dim)
        self.action_dim = int(self.action_dim)
        low = -torch.ones(self.action_dim) if self.action_low is None else self.action_low
        high = torch.ones(self.action_dim) if self.action_high is None else self.action_high
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        if low.numel() != self.action_dim or high.numel() != self.action_dim:
            raise ValueError(
                f"action bounds must have action_dim={self.action_dim} entries;"
                f" got {low.numel()}, {high.numel()}"
            )
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(f"action bounds must be finite with high > low; got low={low}, high={high}")
        self.action_low, self.action_high = low, high

    @classmethod
    def from_world_model(cls, world_model, action_low: Tensor | None = None, action_high: Tensor | None = None,
                         sample: bool = False) -> LatentDynamics:
        """The imagination of any :class:`~lerobot_safety.world_models.base.LatentWorldModel`: one
        ``imagine`` step per transition (``sample``: draw from a stochastic prior), its ``margin`` and, if
        it has a continuation head, its ``continuation``."""

        def step(z: Tensor, a: Tensor) -> Tensor:
            return world_model.imagine(z, a[:, None], sample=sample)[:, 0]

        return cls(step_fn=step, margin_fn=world_model.margin, latent_dim=world_model.latent_dim,
                   action_dim=world_model.action_dim, action_low=action_low, action_high=action_high,
                   continue_fn=world_model.continuation if world_model.has_continuation else None)

    def step(self, z: Tensor, a: Tensor) -> Tensor:
        """One latent step with shape checking (``[B, D], [B, A] -> [B, D]``)."""
        z_next = self.step_fn(z, a)
        if not isinstance(z_next, Tensor) or z_next.shape != z.shape:
            shape = tuple(z_next.shape) if isinstance(z_next, Tensor) else type(z_next).__name__
            raise ValueError(f"step_fn must return a tensor of shape {tuple(z.shape)}; got {shape}")
        return z_next

    def continuation(self, z: Tensor) -> Tensor | None:
        """``P(the episode goes on)`` ``[B]`` through the step that led to ``z`` (``None`` without ``continue_fn``)."""
        if self.continue_fn is None:
            return None
        p = self.continue_fn(z)
        if not isinstance(p, Tensor) or p.reshape(-1).shape != (z.shape[0],):
            shape = tuple(p.shape) if isinstance(p, Tensor) else type(p).__name__
            raise ValueError(f"continue_fn must return shape [{z.shape[0]}]; got {shape}")
        return p.reshape(-1)

    def margin(self, z: Tensor) -> Tensor:
        """The failure margin ``l(z)`` with shape checking (``[B, D] -> [B]``; ``[B, 1]`` is flattened)."""
        margin = self.margin_fn(z)
        if not isinstance(margin, Tensor):
            raise ValueError(f"margin_fn must return a tensor; got {type(margin).__name__}")
        if margin.ndim == 2 and margin.shape[1] == 1:
            margin = margin.squeeze(1)
        if margin.shape != (z.shape[0],):
            raise ValueError(f"margin_fn must return shape [{z.shape[0]}]; got {tuple(margin.shape)}")
        return margin
