r"""Least-restrictive filtering with the learned HJ safety critic, failing closed.

Rule (per batch element): execute the nominal action if the critic certifies it, else the fallback,

.. math::

    a = \begin{cases} a_{nom} & \text{if } Q(z, a_{nom}) > \varepsilon \\
                       \pi(z) & \text{otherwise} \end{cases}

where ``pi(z) ~ argmax_a Q(z, a)`` is the learned fallback actor (paper ``eps = 0.3``).

Fail-closed behaviour
---------------------
The filter never executes an action it could not certify:

* a non-finite ``Q`` value (NaN/inf), a non-finite nominal action, a nominal action outside the
  action box (beyond ``bounds_tolerance``), a nominal action of the wrong shape or type, or an
  exception raised while evaluating the critic -> the **fallback** ``pi(z)`` is executed;
* if the fallback itself cannot be computed (non-finite latent ``z``, non-finite actor output, or an
  exception inside the actor) -> a configurable **safe default** action (zeros, i.e. "no motion" in the
  normalised action space, unless given) is executed.

Every non-nominal choice carries a per-element reason string (see :class:`Reason`) and is logged with
``logging`` at WARNING level for the fail-closed cases (not for ordinary ``Q <= eps`` interventions).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from lerobot_safety.hj.checkpoint import load_hj_networks
from lerobot_safety.hj.networks import HJNetworks

__all__ = ["FilterDecision", "HJSafetyFilter", "Reason", "least_restrictive_filter"]

logger = logging.getLogger(__name__)


class Reason(StrEnum):
    """Why the filter executed what it executed (one per batch element)."""

    ACCEPTED = "accepted"  # Q(z, a_nom) > eps: nominal executed
    Q_BELOW_EPS = "q_below_eps"  # Q(z, a_nom) <= eps: ordinary intervention, fallback executed
    Q_NOT_FINITE = "q_not_finite"
    NOMINAL_NOT_FINITE = "nominal_not_finite"
    NOMINAL_OUT_OF_BOUNDS = "nominal_out_of_bounds"
    NOMINAL_BAD_SHAPE = "nominal_bad_shape"
    CRITIC_ERROR = "critic_error"
    FILTER_ERROR = "filter_error"  # unexpected exception elsewhere in the filter -> fallback
    LATENT_NOT_FINITE = "latent_not_finite"  # fallback impossible -> safe default
    FALLBACK_NOT_FINITE = "fallback_not_finite"  # actor gave NaN/inf -> safe default
    FALLBACK_ERROR = "fallback_error"  # actor raised -> safe default
    LATENT_BAD_SHAPE = "latent_bad_shape"  # z unusable -> safe default


FAIL_CLOSED_REASONS = frozenset(Reason) - {Reason.ACCEPTED, Reason.Q_BELOW_EPS}


@dataclass
class FilterDecision:
    """Outcome of one filtering step for a batch of ``B`` elements.

    Attributes:
        action: ``[B, A]`` executed actions.
        intervened: ``[B]`` bool, ``True`` where the nominal action was *not* executed.
        q_value: ``[B]`` ``Q(z, a_nom)`` (NaN where it could not be computed).
        reason: ``B`` :class:`Reason` values.
        used_safe_default: ``[B]`` bool, ``True`` where even the fallback was unavailable.
        error: message of an exception caught during the step, if any.
    """

    action: Tensor
    intervened: Tensor
    q_value: Tensor
    reason: list[Reason]
    used_safe_default: Tensor
    error: str | None = None

    @property
    def fail_closed(self) -> list[bool]:
        """Per element: did a fail-closed rule (not the ordinary ``Q <= eps`` test) decide?"""
        return [r in FAIL_CLOSED_REASONS for r in self.reason]

    def info(self, prefix: str = "hj_") -> dict[str, list]:
        """Plain-Python per-element summary for eval logs / a gym ``info`` dict."""
        return {
            f"{prefix}intervened": self.intervened.tolist(),
            f"{prefix}q_value": self.q_value.tolist(),
            f"{prefix}reason": [str(r) for r in self.reason],
            f"{prefix}safe_default": self.used_safe_default.tolist(),
        }


def least_restrictive_filter(
    q_nominal: Tensor, nominal_action: Any, fallback_action: Tensor, eps: float
) -> FilterDecision:
    """``a = a_nom if Q(z, a_nom) > eps else fallback``, element-wise, failing closed.

    Args:
        q_nominal: ``[B]`` critic values of the nominal actions.
        nominal_action: ``[B, A]`` nominal actions; anything else (wrong shape, not a tensor) selects
            the fallback for every element, NaN/inf rows select it for those rows.
        fallback_action: ``[B, A]`` fallback actions (assumed valid: the caller ensures it, see
            :meth:`HJSafetyFilter.decide`).
        eps: acceptance threshold (strict ``>``).
    Returns:
        :class:`FilterDecision` (``used_safe_default`` all ``False``).
    """
    if fallback_action.ndim != 2:
        raise ValueError(f"fallback_action must be [B, A]; got {tuple(fallback_action.shape)}")
    b = fallback_action.shape[0]
    q = torch.as_tensor(q_nominal, dtype=torch.float32, device=fallback_action.device).reshape(-1)
    if q.numel() != b:
        q = torch.full((b,), float("nan"), device=fallback_action.device)
    reasons = [Reason.Q_BELOW_EPS] * b
    if not isinstance(nominal_action, Tensor) or nominal_action.shape != fallback_action.shape:
        accept = torch.zeros(b, dtype=torch.bool, device=fallback_action.device)
        reasons = [Reason.NOMINAL_BAD_SHAPE] * b
        return FilterDecision(fallback_action.clone(), ~accept, q, reasons, torch.zeros_like(accept))
    nominal = nominal_action.to(fallback_action)
    nominal_ok = torch.isfinite(nominal).all(-1)
    q_ok = torch.isfinite(q)
    accept = nominal_ok & q_ok & (q > eps)
    action = torch.where(accept.unsqueeze(-1), nominal, fallback_action)
    flags = zip(nominal_ok.tolist(), q_ok.tolist(), accept.tolist(), strict=True)
    for i, (n_ok, qi_ok, acc) in enumerate(flags):
        if not n_ok:
            reasons[i] = Reason.NOMINAL_NOT_FINITE
        elif not qi_ok:
            reasons[i] = Reason.Q_NOT_FINITE
        elif acc:
            reasons[i] = Reason.ACCEPTED
    return FilterDecision(action, ~accept, q, reasons, torch.zeros_like(accept))


class HJSafetyFilter:
    """Least-restrictive HJ filter around trained :class:`HJNetworks` (critic + fallback actor).

    Args:
        networks: trained networks (only ``critic`` and ``actor`` are used; moved to eval mode).
        eps: default acceptance threshold of :meth:`decide` (paper 0.3).
        safe_default: ``[A]`` action used when the fallback cannot be computed (default zeros, clamped
            into the action box).
        bounds_tolerance: nominal actions outside ``[low - tol, high + tol]`` are rejected as
            uncertifiable (the critic was never trained there); ``None`` disables the check.
    """

    def __init__(
        self,
        networks: HJNetworks,
        eps: float = 0.3,
        safe_default: Tensor | None = None,
        bounds_tolerance: float | None = 1e-4,
    ):
        self.networks = networks.eval()
        self.eps = float(eps)
        low, high = networks.action_low.detach(), networks.action_high.detach()
        default = torch.zeros_like(low) if safe_default is None else torch.as_tensor(safe_default).to(low)
        if default.shape != low.shape or not torch.isfinite(default).all():
            raise ValueError(f"safe_default must be a finite [{low.numel()}] tensor; got {default}")
        self.safe_default = torch.maximum(torch.minimum(default, high), low)
        self.bounds_tolerance = bounds_tolerance
        tol = 0.0 if bounds_tolerance is None else float(bounds_tolerance)
        self._accept_low, self._accept_high = low - tol, high + tol  # box a nominal action must lie in

    @classmethod
    def from_file(cls, path: str | Path, device: str | torch.device = "cpu", **kwargs: Any) -> HJSafetyFilter:
        """Load networks saved by :func:`~lerobot_safety.hj.checkpoint.save_hj_networks` (strict) and wrap them."""

        nets, _ = load_hj_networks(path, device)
        return cls(nets, **kwargs)

    @property
    def latent_dim(self) -> int:
        return self.networks.latent_dim

    @property
    def action_dim(self) -> int:
        return self.networks.action_dim

    def _as_batch(self, z: Any) -> tuple[Tensor, bool]:
        """``z`` as float ``[B, D]`` on the networks' device, and whether it came unbatched (``[D]``)."""
        z = torch.as_tensor(z, dtype=torch.float32, device=self.safe_default.device)
        unbatched = z.ndim == 1
        if unbatched:
            z = z.unsqueeze(0)
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"latent must be [D] or [B, D] with D={self.latent_dim}; got {tuple(z.shape)}")
        return z, unbatched

    def _fallback(self, z: Tensor) -> tuple[Tensor, list[Reason | None], str | None]:
        """Actor actions with the safe default where they cannot be computed; per-row failure reasons."""
        b = z.shape[0]
        action = self.safe_default.expand(b, -1).clone()
        reasons: list[Reason | None] = [None] * b
        z_ok = torch.isfinite(z).all(-1)
        error = None
        for i in torch.nonzero(~z_ok).flatten().tolist():
            reasons[i] = Reason.LATENT_NOT_FINITE
        if z_ok.any():
            try:
                with torch.no_grad():
                    out = self.networks.actor(torch.where(z_ok.unsqueeze(-1), z, torch.zeros_like(z)))
                out_ok = torch.isfinite(out).all(-1) & z_ok
                action = torch.where(out_ok.unsqueeze(-1), out, action)
                for i in torch.nonzero(z_ok & ~out_ok).flatten().tolist():
                    reasons[i] = Reason.FALLBACK_NOT_FINITE
            except Exception as exc:  # fail closed: any actor failure -> safe default
                error = f"fallback actor raised {type(exc).__name__}: {exc}"
                reasons = [r if r is not None else Reason.FALLBACK_ERROR for r in reasons]
        return action, reasons, error

    def fallback(self, z: Any) -> Tensor:
        """The fallback action ``pi(z)`` (``[B, A]``, or ``[A]`` for a 1-D ``z``), failing closed.

        Where ``pi(z)`` cannot be computed the safe default is returned and a warning is logged.
        A ``z`` that is not ``[D]``/``[B, D]`` gives the safe default for a batch of one.
        """
        try:
            zb, unbatched = self._as_batch(z)
        except Exception as exc:
            logger.warning("HJ filter: unusable latent (%s); executing safe default", exc)
            return self.safe_default.clone()
        action, reasons, error = self._fallback(zb)
        if error is not None or any(r is not None for r in reasons):
            logger.warning("HJ fallback unavailable (%s); safe default used: %s", error, reasons)
        return action[0] if unbatched else action

    def q_value(self, z: Tensor, action: Tensor) -> Tensor:
        """``Q(z, a)`` for ``[B, D]``/``[B, A]`` inputs (no fail-closed handling; raises on bad input)."""
        with torch.no_grad():
            return self.networks.critic(z, action)

    def decide(self, z: Any, nominal_action: Any, eps: float | None = None) -> FilterDecision:
        """Filter ``nominal_action`` in ``z``: batched ``[B, D]``/``[B, A]`` or unbatched ``[D]``/``[A]``.

        Never raises for bad latents, bad nominal actions or failing networks: see the module
        docstring for the fail-closed rules. The returned tensors are always batched (``[B, A]``,
        ``[B]``). ``eps`` defaults to the filter's; a NaN ``eps`` rejects every nominal action.
        """
        eps = self.eps if eps is None else float(eps)
        try:
            zb, _ = self._as_batch(z)
        except Exception as exc:
            return self._safe_default_decision(1, Reason.LATENT_BAD_SHAPE, f"unusable latent: {exc}")
        try:
            result = self._decide(zb, nominal_action, eps)
        except Exception as exc:  # last line of defence: fallback where computable, else safe default
            msg = f"filter raised {type(exc).__name__}: {exc}"
            fallback, fb_reasons, error = self._fallback(zb)
            reasons = [r if r is not None else Reason.FILTER_ERROR for r in fb_reasons]
            b = zb.shape[0]
            used_default = torch.tensor([r is not None for r in fb_reasons], device=zb.device)
            result = FilterDecision(
                fallback,
                torch.ones(b, dtype=torch.bool, device=zb.device),
                torch.full((b,), float("nan"), device=zb.device),
                reasons,
                used_default,
                msg + (f"; {error}" if error else ""),
            )
        if any(result.fail_closed):
            logger.warning(
                "HJ filter failed closed: %s%s",
                [str(r) for r in result.reason if r in FAIL_CLOSED_REASONS],
                f" ({result.error})" if result.error else "",
            )
        return result

    __call__ = decide

    def _safe_default_decision(self, b: int, reason: Reason, error: str) -> FilterDecision:
        dev = self.safe_default.device
        yes = torch.ones(b, dtype=torch.bool, device=dev)
        nan = torch.full((b,), float("nan"), device=dev)
        logger.warning("HJ filter: %s; executing safe default", error)
        return FilterDecision(self.safe_default.expand(b, -1).clone(), yes, nan, [reason] * b, yes, error)

    def _decide(self, zb: Tensor, nominal_action: Any, eps: float) -> FilterDecision:
        """Fast path: critic on the nominal action, the actor only if some element is rejected.

        Anything invalid (shape, non-finite value, out-of-box nominal, exception) defers to the
        element-wise :meth:`_decide_checked`. Skipping the actor when every nominal action is
        accepted halves the batch-1 latency of the common (non-intervening) step.
        """
        b = zb.shape[0]
        nominal = nominal_action
        if isinstance(nominal, Tensor) and nominal.ndim == 1 and b == 1:
            nominal = nominal.unsqueeze(0)
        if not (isinstance(nominal, Tensor) and nominal.shape == (b, self.action_dim)):
            return self._decide_checked(zb, nominal, eps)
        nominal = nominal.to(zb)
        try:
            with torch.no_grad():
                q = self.networks.critic(zb, nominal).float()
        except Exception:
            return self._decide_checked(zb, nominal, eps)
        valid = torch.isfinite(torch.cat([zb, nominal, q.unsqueeze(-1)], dim=-1)).all()
        if self.bounds_tolerance is not None:
            valid = valid & ((nominal >= self._accept_low) & (nominal <= self._accept_high)).all()
        if not bool(valid):
            return self._decide_checked(zb, nominal, eps)
        accept = q > eps
        accepted = accept.tolist()
        reasons = [Reason.ACCEPTED if ok else Reason.Q_BELOW_EPS for ok in accepted]
        if all(accepted):
            return FilterDecision(nominal.clone(), ~accept, q, reasons, torch.zeros_like(accept))
        try:
            with torch.no_grad():
                fallback = self.networks.actor(zb)
        except Exception:
            return self._decide_checked(zb, nominal, eps)
        if not bool(torch.isfinite(fallback).all()):
            return self._decide_checked(zb, nominal, eps)
        action = torch.where(accept.unsqueeze(-1), nominal, fallback)
        return FilterDecision(action, ~accept, q, reasons, torch.zeros_like(accept))

    def _decide_checked(self, zb: Tensor, nominal: Any, eps: float) -> FilterDecision:
        """Element-wise fail-closed path, taken whenever the fast path finds anything invalid."""
        b = zb.shape[0]
        fallback, fb_reasons, error = self._fallback(zb)
        q = torch.full((b,), float("nan"), device=zb.device)
        critic_failed = False
        out_of_bounds = torch.zeros(b, dtype=torch.bool, device=zb.device)
        if isinstance(nominal, Tensor) and nominal.shape == (b, self.action_dim):
            nominal = nominal.to(zb)
            if self.bounds_tolerance is not None:
                out_of_bounds = ((nominal < self._accept_low) | (nominal > self._accept_high)).any(-1)
            try:
                with torch.no_grad():
                    q = self.networks.critic(zb, nominal).float()
            except Exception as exc:  # fail closed: any critic failure -> fallback
                critic_failed = True
                error = (error + "; " if error else "") + f"critic raised {type(exc).__name__}: {exc}"
        decision = least_restrictive_filter(q, nominal, fallback, eps)

        latent_ok = torch.tensor([r is None for r in fb_reasons], device=zb.device)  # fallback computable
        z_ok = torch.isfinite(zb).all(-1)
        accept = ~decision.intervened & ~out_of_bounds & z_ok
        reasons = decision.reason
        for i, (acc, oob) in enumerate(zip(accept.tolist(), out_of_bounds.tolist(), strict=True)):
            if acc:
                continue
            if fb_reasons[i] is not None:  # even the fallback failed: safe default executed
                reasons[i] = fb_reasons[i]
            elif critic_failed and reasons[i] == Reason.Q_NOT_FINITE:
                reasons[i] = Reason.CRITIC_ERROR
            elif oob and reasons[i] == Reason.ACCEPTED:
                reasons[i] = Reason.NOMINAL_OUT_OF_BOUNDS
        action = torch.where(accept.unsqueeze(-1), decision.action, fallback)
        return FilterDecision(action, ~accept, q, reasons, ~latent_ok & ~accept, error)
