"""Conformal calibration of a model-predictive shield's failure threshold.

Setting. A shield rolls a candidate action chunk through the world model and *accepts* it iff
``max_k p_fail(z_k) < eps``. To choose ``eps`` we take ``n`` calibration trajectories that really
failed, and for each the chunk that led to the failure, with its worst-case predicted failure
probability ``m_i = max_k p_fail``. Non-conformity scores are ``s_i = 1 - m_i`` (high score = the
model did not see the failure coming).

Threshold. With ``k = ceil((n + 1)(1 - alpha))`` let ``q`` be the ``k``-th smallest score, i.e.
the ``ceil((n+1)(1-alpha))/n`` empirical quantile of the scores, and ``eps = 1 - q``. Since the
``k``-th smallest score is ``1 -`` the ``k``-th largest ``m_i``, ``eps`` is returned as that
calibration probability itself (no floating-point round trip), and ``q = 1 - eps``.

Guarantee. If the calibration chunks and a new failure-inducing chunk are exchangeable, then
``P(accept) = P(m_new < eps) = P(s_new > q) <= 1 - k/(n+1) <= alpha``: the new score exceeds the
``k``-th smallest of the ``n`` calibration scores only if it ranks among the top ``n + 1 - k`` of
all ``n + 1`` scores, which has probability at most ``(n + 1 - k)/(n + 1)``. Ties only make the
strict inequality rarer, so the bound also holds for discrete scores. For continuous scores
the false-acceptance rate is at least ``alpha - 1/(n+1)``.

``alpha`` is read as the decimal number it prints as (``0.1`` means exactly 1/10), so that
``k`` is not shifted by binary round-off, e.g. ``(9 + 1) * (1 - 0.3)`` is computed as exactly 7.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any

import numpy as np

__all__ = ["conformal_rank", "conformal_report", "conformal_threshold", "minimum_calibration_samples"]


def _alpha_fraction(alpha: float) -> Fraction:
    """Validate ``alpha`` in ``(0, 1)`` and return it as an exact fraction of its decimal form."""
    try:
        value = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha must be a number in (0, 1); got {alpha!r}") from None
    if not 0.0 < value < 1.0:  # also rejects NaN
        raise ValueError(f"alpha must lie strictly between 0 and 1; got {alpha!r}")
    return Fraction(repr(value))


def conformal_rank(n: int, alpha: float) -> int:
    """``k = ceil((n + 1)(1 - alpha))``, computed in exact rational arithmetic."""
    return math.ceil((n + 1) * (1 - _alpha_fraction(alpha)))


def minimum_calibration_samples(alpha: float) -> int:
    """Smallest ``n >= 1`` with ``ceil((n + 1)(1 - alpha)) <= n``, i.e. ``n >= ceil(1/alpha) - 1``.

    Found by an exact search with :func:`conformal_rank` (the condition is monotone in ``n``),
    started just below the closed-form value so that it takes a couple of steps.
    """
    a = _alpha_fraction(alpha)
    n = max(1, math.ceil(1 / a) - 3)
    while conformal_rank(n, alpha) > n:
        n += 1
    while n > 1 and conformal_rank(n - 1, alpha) <= n - 1:
        n -= 1
    return n


def _validated_probs(max_fail_probs: Any) -> np.ndarray:
    """Flatten ``max_fail_probs`` (sequence, numpy array or torch tensor) to float64 in ``[0, 1]``."""
    if hasattr(max_fail_probs, "detach"):  # torch tensor, without importing torch here
        max_fail_probs = max_fail_probs.detach().cpu().numpy()
    try:
        probs = np.asarray(max_fail_probs, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError("max_fail_probs must be numeric probabilities") from None
    if probs.size == 0:
        raise ValueError("max_fail_probs is empty: conformal calibration needs at least one failure")
    if np.isnan(probs).any():
        raise ValueError(f"max_fail_probs contains {int(np.isnan(probs).sum())} NaN value(s)")
    if probs.min() < 0.0 or probs.max() > 1.0:
        raise ValueError(
            f"max_fail_probs must lie in [0, 1]; got values in [{probs.min()}, {probs.max()}]"
        )
    return probs


def conformal_report(max_fail_probs: Any, alpha: float) -> dict[str, float | int]:
    """Compute the conformal threshold and its ingredients.

    Args:
        max_fail_probs: worst-case predicted failure probabilities ``max_k p_fail`` (in ``[0, 1]``)
            of the ``n`` calibration chunks that really led to a failure.
        alpha: tolerated probability of accepting a failure-inducing chunk, in ``(0, 1)``.

    Returns:
        ``{"n", "alpha", "k", "q", "eps", "min_n"}``: ``k = ceil((n+1)(1-alpha))``, ``q`` the
        ``k``-th smallest score ``1 - max_fail_probs``, ``eps = 1 - q`` (exactly the ``k``-th
        largest probability), and ``min_n`` = :func:`minimum_calibration_samples`.

    Raises:
        ValueError: empty input, NaN or out-of-range probabilities, ``alpha`` outside ``(0, 1)``, or
            too few samples (``k > n``) for the requested ``alpha``.
    """
    _alpha_fraction(alpha)  # validate alpha before the data
    probs = _validated_probs(max_fail_probs)
    n = probs.size
    k = conformal_rank(n, alpha)
    if k > n:
        raise ValueError(
            f"conformal calibration with alpha={alpha} needs at least "
            f"{minimum_calibration_samples(alpha)} failure samples (ceil((n+1)(1-alpha)) <= n); "
            f"got n={n}"
        )
    eps = float(np.sort(probs)[::-1][k - 1])  # k-th largest probability == 1 - (k-th smallest score)
    return {
        "n": n,
        "alpha": float(alpha),
        "k": k,
        "q": 1.0 - eps,
        "eps": eps,
        "min_n": minimum_calibration_samples(alpha),
    }


def conformal_threshold(max_fail_probs: Any, alpha: float) -> float:
    """Shield threshold ``eps``: accept a chunk iff ``max_k p_fail < eps`` (strict).

    See :func:`conformal_report` for the arguments, the errors and the module docstring for the
    formula and the guarantee ``P(accept a failure-inducing chunk) <= alpha``.
    """
    return float(conformal_report(max_fail_probs, alpha)["eps"])
