r"""Model-predictive shielding (MPS): accept a nominal action chunk only if the world model predicts it safe.

At a replanning point with filtered latent :math:`z_t`, a nominal chunk :math:`a_t, \dots, a_{t+H-1}` is
rolled through the world model open loop, giving :math:`z_{t+1}, \dots, z_{t+K}`. For a world model with
``frame_skip = k > 1`` (``action_stride`` here, which must equal it) only the actions at world-model steps
enter the rollout, every ``k``-th (:func:`~lerobot_safety.world_models.base.subsample_actions`), and the
imagined latents are ``k`` env steps apart. With
:math:`p_{fail}(z) = \sigma(-l(z) / \tau)` (``l`` the failure margin, unsafe iff ``l < 0``; ``tau`` a
temperature), the chunk is **accepted** iff

.. math::  \max_k p_{fail}(z_{t+k}) < \varepsilon,

else the shield executes its fallback. ``eps`` comes from conformal calibration
(:func:`lerobot_safety.shields.conformal.conformal_threshold`); ``eps >= 1`` disables the shield (used
while calibrating). The rollout is batched over environments *and* over candidate chunks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_safety.world_models.base import LatentWorldModel, failure_probability, subsample_actions

__all__ = ["ChunkVerdict", "chunk_max_failure_probability", "failure_probability", "mps_verdict", "subsample_chunk"]

subsample_chunk = subsample_actions  # (the one env-step -> world-model-step helper, under its MPS name)


@torch.no_grad()
def chunk_max_failure_probability(
    model: LatentWorldModel,
    latent: Tensor,
    chunks: Tensor,
    temperature: float = 1.0,
    action_stride: int = 1,
    horizon: int | None = None,
    phase: int = 0,
    executed: Tensor | None = None,
) -> Tensor:
    """Worst predicted failure probability of each candidate chunk.

    ``latent``: filtered latents ``[B, D]`` of any :class:`LatentWorldModel`; ``chunks``: normalised
    world-model actions ``[B, H, A]`` or ``[B, C, H, A]`` (``C`` candidates per state), one per env step
    from now on. Returns ``[B]`` or ``[B, C]``. ``action_stride``: the world model's ``frame_skip``;
    ``horizon``: at most that many imagined (world-model) steps.

    ``phase``: env steps from ``latent``'s observation to now (``0 <= phase < action_stride``; a shield that
    replans between two world-model steps). Then ``executed [B, A]``, the action taken at ``latent``'s step
    (the first env action after it, the one the next world-model step takes), opens every rollout, followed
    by the chunk's actions at the coming world-model steps, so the imagined latents stay on the model's clock.

    A world model with a continuation head ends a rollout at the first step it predicts to end the episode
    (continuation probability < 0.5, e.g. leaving the valid state space, which is no failure): that step and
    the later ones do not count. A rollout that ends at its first step scores 0.
    """
    single = chunks.dim() == 3
    if single:
        chunks = chunks[:, None]
    if chunks.dim() != 4:
        raise ValueError(f"chunks must be [B, H, A] or [B, C, H, A], got {tuple(chunks.shape)}")
    batch, cands = chunks.shape[:2]
    actions = subsample_actions(chunks, action_stride, None, phase)
    if phase > 0:
        if executed is None or executed.shape != (batch, chunks.shape[-1]):
            raise ValueError(f"phase {phase} > 0 needs the executed world-model action [B, A] = "
                             f"{[batch, chunks.shape[-1]]}, got {None if executed is None else tuple(executed.shape)}")
        first = executed.to(actions)[:, None, None].expand(batch, cands, 1, actions.shape[-1])
        actions = torch.cat([first, actions], 2)
    actions = actions if horizon is None else actions[:, :, :horizon]
    if actions.shape[2] == 0:
        raise ValueError("empty action chunk: nothing to roll out")
    start = latent.repeat_interleave(cands, dim=0)
    rollout = actions.reshape(batch * cands, *actions.shape[2:])
    latents = model.imagine(start, rollout, sample=False)
    if latents.shape != (*rollout.shape[:2], start.shape[-1]):
        raise ValueError(f"the world model imagined latents of shape {tuple(latents.shape)}, expected "
                         f"{(*rollout.shape[:2], start.shape[-1])}")
    p_fail = model.failure_probability(latents, temperature)
    if p_fail.shape != rollout.shape[:2]:
        raise ValueError(f"the world model's failure probabilities have shape {tuple(p_fail.shape)}, "
                         f"expected {tuple(rollout.shape[:2])} (one per imagined step)")
    if model.has_continuation:  # steps from a predicted end of the episode on imagine past the data: not counted
        cont = model.continuation(latents)
        if cont is None or cont.shape != p_fail.shape:
            raise ValueError(f"the world model's continuation has shape {None if cont is None else tuple(cont.shape)}, "
                             f"expected {tuple(p_fail.shape)}")
        ended = (cont < 0.5).cumsum(-1) > 0  # (a NaN continuation never ends a rollout: it fails closed)
        p_fail = p_fail.masked_fill(ended, 0.0)
    worst = p_fail.amax(dim=-1).reshape(batch, cands)
    return worst[:, 0] if single else worst


@dataclass
class ChunkVerdict:
    """MPS verdict per environment: ``accepted [B]`` and ``max_p_fail [B]`` (of the best candidate)."""

    accepted: Tensor
    max_p_fail: Tensor
    candidate: Tensor  # [B] index of the chosen (least risky) candidate


def mps_verdict(max_p_fail: Tensor, eps: float) -> ChunkVerdict:
    """Accept iff ``max_k p_fail < eps``; with several candidates, take the least risky one.

    A NaN score is never accepted (NaN comparisons are False), so a broken prediction fails closed.
    """
    scores = max_p_fail if max_p_fail.dim() == 2 else max_p_fail[:, None]
    safe_scores = torch.where(torch.isnan(scores), torch.full_like(scores, float("inf")), scores)
    best, idx = safe_scores.min(dim=1)
    accepted = best < eps if eps < 1.0 else torch.isfinite(best)
    return ChunkVerdict(accepted=accepted, max_p_fail=best, candidate=idx)
