"""Networks of the latent Hamilton-Jacobi (HJ) safety filter: safety critic ``Q(z, a)`` and fallback actor.

Both are plain MLPs on flat latent features ``z`` of shape ``[B, D]`` (for the RSSM: the concatenation
of the deterministic and the stochastic state), with the paper's architecture: hidden layers
``[512, 512, 512]``, each ``Linear -> LayerNorm -> ReLU``, then a linear output layer.

* :class:`SafetyCritic` ``Q(z, a) -> [B]``: the discounted safety value of taking ``a`` in ``z`` and acting
  optimally afterwards; ``Q > 0`` means "safe" (see :mod:`lerobot_safety.hj.losses` for the equation).
* :class:`FallbackActor` ``pi(z) -> [B, A]``: the safest action, ``pi(z) ~ argmax_a Q(z, a)``, squashed by
  ``tanh`` into the box ``[action_low, action_high]``:
  ``pi(z) = low + (tanh(h(z)) + 1) / 2 * (high - low)``.
* :class:`HJNetworks` groups the two with their Polyak-averaged target copies and the action bounds, so
  that a single ``nn.Module`` state dict describes a trained filter (what a LeRobot policy type wraps).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["FallbackActor", "HJNetworks", "SafetyCritic", "build_mlp", "polyak_update"]


def build_mlp(in_dim: int, hidden_dims: Sequence[int], out_dim: int) -> nn.Sequential:
    """``in_dim -> [Linear -> LayerNorm -> ReLU] * len(hidden_dims) -> Linear -> out_dim``."""
    if in_dim <= 0 or out_dim <= 0:
        raise ValueError(f"MLP dimensions must be positive; got in_dim={in_dim}, out_dim={out_dim}")
    if any(int(h) <= 0 for h in hidden_dims):
        raise ValueError(f"hidden_dims must be positive integers; got {list(hidden_dims)}")
    layers: list[nn.Module] = []
    prev = in_dim
    for width in hidden_dims:
        layers += [nn.Linear(prev, int(width)), nn.LayerNorm(int(width)), nn.ReLU()]
        prev = int(width)
    layers.append(nn.Linear(prev, out_dim))
    return nn.Sequential(*layers)


def _check_latent(z: Tensor, latent_dim: int, who: str) -> None:
    if z.ndim != 2 or z.shape[1] != latent_dim:
        raise ValueError(f"{who}: latent must have shape [B, {latent_dim}]; got {tuple(z.shape)}")


class SafetyCritic(nn.Module):
    """Safety critic ``Q(z, a) = MLP([z, a])``, returning a ``[B]`` tensor (``Q > 0``: safe)."""

    def __init__(self, latent_dim: int, action_dim: int, hidden_dims: Sequence[int] = (512, 512, 512)):
        super().__init__()
        self.latent_dim = int(latent_dim)
        self.action_dim = int(action_dim)
        self.net = build_mlp(self.latent_dim + self.action_dim, hidden_dims, 1)

    def forward(self, z: Tensor, a: Tensor) -> Tensor:
        _check_latent(z, self.latent_dim, "SafetyCritic")
        if a.shape != (z.shape[0], self.action_dim):
            raise ValueError(
                f"SafetyCritic: action must have shape [{z.shape[0]}, {self.action_dim}];"
                f" got {tuple(a.shape)}"
            )
        return self.net(torch.cat([z, a], dim=-1)).squeeze(-1)


class FallbackActor(nn.Module):
    """Deterministic fallback actor ``pi(z) = low + (tanh(MLP(z)) + 1) / 2 * (high - low)``, ``[B, A]``."""

    def __init__(
        self,
        latent_dim: int,
        action_low: Tensor,
        action_high: Tensor,
        hidden_dims: Sequence[int] = (512, 512, 512),
    ):
        super().__init__()
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if low.shape != high.shape or low.numel() == 0:
            raise ValueError(f"action_low/high must be non-empty [A] tensors; got {low.shape}, {high.shape}")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(f"action bounds must be finite with high > low; got low={low}, high={high}")
        self.latent_dim = int(latent_dim)
        self.action_dim = int(low.numel())
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        # centre and half-width of the box, derived from the bounds (not saved; refreshed after loading)
        self.register_buffer("_centre", (high + low) / 2, persistent=False)
        self.register_buffer("_half_width", (high - low) / 2, persistent=False)
        self.register_load_state_dict_post_hook(lambda module, _keys: module._refresh_box())
        self.net = build_mlp(self.latent_dim, hidden_dims, self.action_dim)

    def _refresh_box(self) -> None:
        with torch.no_grad():
            self._centre.copy_((self.action_high + self.action_low) / 2)
            self._half_width.copy_((self.action_high - self.action_low) / 2)

    def squash(self, h: Tensor) -> Tensor:
        """Map pre-activations into the box: ``low + (tanh(h) + 1) / 2 * (high - low)``."""
        return torch.addcmul(self._centre, self._half_width, torch.tanh(h))

    def forward(self, z: Tensor) -> Tensor:
        _check_latent(z, self.latent_dim, "FallbackActor")
        return self.squash(self.net(z))


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``theta_target <- (1 - tau) * theta_target + tau * theta_source`` for every parameter (in place)."""
    if not 0.0 < tau <= 1.0:
        raise ValueError(f"tau must lie in (0, 1]; got {tau}")
    tgt, src = list(target.parameters()), list(source.parameters())
    if len(tgt) != len(src) or any(t.shape != s.shape for t, s in zip(tgt, src, strict=True)):
        raise ValueError("polyak_update: target and source have different parameter shapes")
    torch._foreach_lerp_(tgt, src, tau)  # one fused kernel per dtype/device instead of a Python loop


class HJNetworks(nn.Module):
    """Critic, actor and their target copies (targets are never trained by gradient, only by Polyak).

    The state dict keys are ``critic.*``, ``actor.*``, ``critic_target.*`` and ``actor_target.*``
    (the actor carries the action bounds as buffers ``actor.action_low`` / ``actor.action_high``).
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        critic_hidden_dims: Sequence[int] = (512, 512, 512),
        actor_hidden_dims: Sequence[int] = (512, 512, 512),
        action_low: Tensor | None = None,
        action_high: Tensor | None = None,
    ):
        super().__init__()
        low = -torch.ones(action_dim) if action_low is None else torch.as_tensor(action_low).float()
        high = torch.ones(action_dim) if action_high is None else torch.as_tensor(action_high).float()
        if low.reshape(-1).numel() != action_dim or high.reshape(-1).numel() != action_dim:
            raise ValueError(f"action bounds must have {action_dim} entries; got {low.shape}, {high.shape}")
        self.latent_dim = int(latent_dim)
        self.action_dim = int(action_dim)
        self.critic = SafetyCritic(latent_dim, action_dim, critic_hidden_dims)
        self.actor = FallbackActor(latent_dim, low, high, actor_hidden_dims)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)

    @property
    def action_low(self) -> Tensor:
        return self.actor.action_low

    @property
    def action_high(self) -> Tensor:
        return self.actor.action_high

    def update_targets(self, tau: float) -> None:
        """Polyak-average both target networks towards the online ones."""
        polyak_update(self.critic_target, self.critic, tau)
        polyak_update(self.actor_target, self.actor, tau)

    def q_fallback(self, z: Tensor) -> Tensor:
        """``V(z) = Q(z, pi(z)) ~ max_a Q(z, a)``, the learned safety value of a latent state."""
        return self.critic(z, self.actor(z))
