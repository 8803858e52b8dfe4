r"""Model-predictive shielding (MPS): accept a nominal action chunk only if the world model predicts it safe.

At a replanning point with filtered latent :math:`z_t`, a nominal chunk :math:`a_t, \dots, a_{t+H-1}` is
rolled through the world model open loop (optionally every ``action_stride``-th action, for a world model
trained at a lower rate than the policy), giving :math:`z_{t+1}, \dots, z_{t+K}`. With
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

from lerobot_safety.world_models.base import LatentWorldModel, failure_probability

__all__ = ["ChunkVerdict", "chunk_max_failure_probability", "failure_probability", "mps_verdict", "subsample_chunk"]


def subsample_chunk(chunk: Tensor, action_stride: int, horizon: int | None = None) -> Tensor:
    """Every ``action_stride``-th action of ``chunk [..., H, A]`` (first included), at most ``horizon``."""
    if action_stride < 1:
        raise ValueError(f"action_stride must be >= 1, got {action_stride}")
    out = chunk[..., ::action_stride, :]
    return out if horizon is None else out[..., :horizon, :]


@torch.no_grad()
def chunk_max_failure_probability(
    model: LatentWorldModel,
    latent: Tensor,
    chunks: Tensor,
    temperature: float = 1.0,
    action_stride: int = 1,
    horizon: int | None = None,
) -> Tensor:
    """Worst predicted failure probability of each candidate chunk.

    ``latent``: filtered latents ``[B, D]`` of any :class:`LatentWorldModel`; ``chunks``: normalised
    world-model actions ``[B, H, A]`` or ``[B, C, H, A]`` (``C`` candidates per state). Returns ``[B]`` or
    ``[B, C]``.
    """
    single = chunks.dim() == 3
    if single:
        chunks = chunks[:, None]
    if chunks.dim() != 4:
        raise ValueError(f"chunks must be [B, H, A] or [B, C, H, A], got {tuple(chunks.shape)}")
    batch, cands = chunks.shape[:2]
    actions = subsample_chunk(chunks, action_stride, horizon)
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
