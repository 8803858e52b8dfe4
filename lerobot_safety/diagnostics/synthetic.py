"""Grouped data with a known mutual information, to validate :func:`~lerobot_safety.diagnostics.stats.observability_probe`.

Model (per sample, exactly): ``y ~ Bernoulli(prior)`` and ``x = M (e + y * separation * u)`` with
``e ~ N(0, I_D)``, a fixed unit vector ``u`` and a fixed invertible ``M = Q diag(sqrt(lambda)) Q^T``
(random rotation ``Q``, covariance spectrum ``lambda_i = i^-spectrum_decay``, like the decaying spectrum of
learned embeddings; ``spectrum_decay = 0``: isotropic). ``M`` is invertible and the class covariance is
shared, so only the projection on ``u`` of ``M^-1 x`` carries information and

    I(Y; X) = H(Y) - E_s[ H(P(y = 1 | s)) ],   s | y ~ N(y * separation, 1),

a one-dimensional integral (:func:`gaussian_normalized_mi`), whatever ``M``. Samples come in groups that mimic
trajectories: within a group the labels follow a two-state Markov chain started from (and keeping) the
stationary law ``Bernoulli(prior)``, and the noise is a stationary Gaussian AR(1) process per dimension.
Both keep every single sample's joint law of ``(x, y)`` exactly the one above, so the per-sample
``I(Y; X)`` stays known while samples of one group are strongly correlated, as frames of a trajectory are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.integrate
import scipy.optimize
import scipy.stats

__all__ = ["GroupedProbeData", "gaussian_normalized_mi", "grouped_gaussian_data", "separation_for_normalized_mi"]


def _h2(p: float) -> float:
    return -sum(q * math.log2(q) for q in (p, 1.0 - p) if q > 0.0)


def gaussian_normalized_mi(prior: float, separation: float) -> float:
    """``I(Y; X) / H(Y)`` of the model above, by adaptive quadrature (scipy.integrate.quad) of
    ``p(s) H(P(y = 1 | s))`` with ``P(y = 1 | s) = prior N(s - separation) / p(s)``."""
    if not 0.0 < prior < 1.0:
        raise ValueError(f"prior must lie in (0, 1); got {prior}")
    norm = scipy.stats.norm

    def integrand(s: float) -> float:
        safe, unsafe = (1.0 - prior) * norm.pdf(s), prior * norm.pdf(s - separation)
        total = safe + unsafe
        return total * _h2(unsafe / total) if total > 0.0 else 0.0

    lo, hi = min(0.0, separation) - 12.0, max(0.0, separation) + 12.0
    cond, _ = scipy.integrate.quad(integrand, lo, hi, limit=400, points=[0.0, separation], epsabs=1e-12)
    return (_h2(prior) - cond) / _h2(prior)


def separation_for_normalized_mi(level: float, prior: float) -> float:
    """The ``separation`` at which :func:`gaussian_normalized_mi` equals ``level`` (in ``(0, 1)``)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1); got {level}")
    return float(scipy.optimize.brentq(lambda s: gaussian_normalized_mi(prior, s) - level, 1e-6, 40.0, xtol=1e-12))


@dataclass(frozen=True)
class GroupedProbeData:
    """Samples of :func:`grouped_gaussian_data`: ``embeddings [N, D]``, ``labels [N]`` (bool, True =
    unsafe), ``groups [N]``, the true per-sample ``I(Y; X) / H(Y)``, the class separation and the Bayes
    log-odds ``log P(y=1|x) / P(y=0|x)`` of every sample (the ideal probe)."""

    embeddings: np.ndarray
    labels: np.ndarray
    groups: np.ndarray
    true_normalized_mi: float
    separation: float
    bayes_logits: np.ndarray


def grouped_gaussian_data(
    level: float,
    *,
    n_groups: int = 110,
    frames: int = 75,
    dim: int = 128,
    prior: float = 0.3,
    label_switch: float = 0.05,
    noise_correlation: float = 0.8,
    spectrum_decay: float = 1.0,
    seed: int = 0,
) -> GroupedProbeData:
    """``n_groups`` groups of ``frames`` samples with true ``I(Y; X) / H(Y) = level``.

    Args:
        level: the true normalised mutual information.
        dim: embedding dimension ``D``.
        prior: stationary unsafe probability.
        label_switch: the label chain's ``P(0 -> 1) = label_switch * prior`` and
            ``P(1 -> 0) = label_switch * (1 - prior)`` (stationary law ``prior``; lag-1 label
            autocorrelation ``1 - label_switch``).
        noise_correlation: lag-1 autocorrelation ``rho`` of the AR(1) noise,
            ``e_t = rho e_{t-1} + sqrt(1 - rho^2) n_t`` with ``e_0, n_t ~ N(0, I)``.
        spectrum_decay: exponent ``a`` of the covariance spectrum ``lambda_i = i^-a`` (0: isotropic).
        seed: seed of everything (direction, labels, noise).
    """
    if not 0.0 <= noise_correlation < 1.0:
        raise ValueError(f"noise_correlation must lie in [0, 1); got {noise_correlation}")
    if not 0.0 < label_switch <= 1.0:
        raise ValueError(f"label_switch must lie in (0, 1]; got {label_switch}")
    sep = separation_for_normalized_mi(level, prior)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=dim)
    u /= np.linalg.norm(u)
    up, down = label_switch * prior, label_switch * (1.0 - prior)
    y = np.empty((n_groups, frames), dtype=bool)
    y[:, 0] = rng.random(n_groups) < prior
    for t in range(1, frames):
        r = rng.random(n_groups)
        y[:, t] = np.where(y[:, t - 1], r >= down, r < up)
    noise = np.empty((n_groups, frames, dim))
    noise[:, 0] = rng.normal(size=(n_groups, dim))
    innov = math.sqrt(1.0 - noise_correlation**2)
    for t in range(1, frames):
        noise[:, t] = noise_correlation * noise[:, t - 1] + innov * rng.normal(size=(n_groups, dim))
    white = (noise + (y[..., None] * sep) * u).reshape(n_groups * frames, dim)
    bayes = math.log(prior / (1.0 - prior)) + sep * (white @ u) - 0.5 * sep * sep
    x = white
    if spectrum_decay != 0.0:
        q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
        scale = np.arange(1, dim + 1, dtype=np.float64) ** (-0.5 * spectrum_decay)
        x = (white @ q) * scale @ q.T  # x M with the symmetric M = Q diag(sqrt(lambda)) Q^T
    return GroupedProbeData(
        embeddings=x,
        labels=y.reshape(-1),
        groups=np.repeat(np.arange(n_groups), frames),
        true_normalized_mi=gaussian_normalized_mi(prior, sep),
        separation=sep,
        bayes_logits=bayes,
    )
