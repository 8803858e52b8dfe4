r"""Losses of the discounted latent Hamilton-Jacobi (HJ) safety value, learned by DDPG in imagination.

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
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_safety.hj.networks import HJNetworks
from lerobot_safety.hj.replay import Transitions

__all__ = ["hj_actor_loss", "hj_critic_loss", "hj_ddpg_loss", "hj_target", "margin_reward"]


def margin_reward(margin: Tensor, margin_lambda: float) -> Tensor:
    """``r = tanh(lambda * l)``: bounded in ``(-1, 1)``, same sign as the margin ``l``."""
    return torch.tanh(margin_lambda * margin)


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

    A ``terminal`` transition (the env ends the episode with it, e.g. the vehicle leaves the valid state
    space) is absorbing at ``z``: its target is ``r(z)`` itself (``V(z') := r(z)`` in the backup), and ``z'``,
    a state the data never shows, is not read.
    """
    with torch.no_grad():
        next_value = nets.critic_target(batch.z_next, nets.actor_target(batch.z_next))
        if batch.terminal is not None:
            next_value = torch.where(batch.terminal, batch.r, next_value)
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
