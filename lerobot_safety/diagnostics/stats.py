"""Statistics for the diagnostics of safe latent world models.

Three tools live here:

* :func:`observability_probe` -- how much information an embedding carries about the safety label,
  measured as a Barber-Agakov lower bound on the mutual information ``I(Y; X)`` obtained from a
  temperature-scaled linear probe.
* :func:`safety_confusion` -- the TS / FS / FU / TU table of open-loop safety predictions and F1.
* :func:`wilson_interval` -- Wilson score interval for a binomial rate, with Newcombe's (1998)
  continuity correction (his method 4) by default; :func:`two_proportion_test` compares two such rates.

Label convention everywhere: ``1`` (or ``True``) means *unsafe*, ``0`` (``False``) means *safe*.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.stats
import torch

__all__ = [
    "L2_GRID",
    "ProbeResult",
    "SafetyConfusion",
    "observability_probe",
    "safety_confusion",
    "to_numpy",
    "two_proportion_test",
    "wilson_interval",
]

_LN2 = math.log(2.0)


# --------------------------------------------------------------------------------------------------
# input helpers
# --------------------------------------------------------------------------------------------------
def to_numpy(x: Any) -> np.ndarray:
    """Return ``x`` as a numpy array (torch tensors are detached and moved to the CPU first)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _as_binary(x: Any, name: str) -> np.ndarray:
    """Convert ``x`` to a flat ``bool`` array, raising ``ValueError`` unless every value is 0 or 1."""
    arr = to_numpy(x)
    if arr.dtype == bool:
        return arr.reshape(-1)
    if not (np.issubdtype(arr.dtype, np.number)):
        raise ValueError(f"{name} must be boolean or numeric with values in {{0, 1}}; got dtype {arr.dtype}")
    flat = arr.reshape(-1)
    bad = ~((flat == 0) | (flat == 1))  # NaN compares unequal to both, so it is caught here too
    if bad.any():
        examples = np.unique(flat[bad])[:5].tolist()
        raise ValueError(
            f"{name} must contain only 0 (safe) and 1 (unsafe); found {int(bad.sum())} other value(s), "
            f"e.g. {examples}"
        )
    return flat == 1


def _binary_entropy_bits(p: float) -> float:
    """``H(p) = -p log2 p - (1-p) log2 (1-p)`` in bits, with ``0 log 0 = 0``."""
    return -sum(q * math.log2(q) for q in (p, 1.0 - p) if q > 0.0)


# --------------------------------------------------------------------------------------------------
# observability probe
# --------------------------------------------------------------------------------------------------
L2_GRID = (10.0, 1.0, 1e-1, 1e-2, 1e-3)
"""Default candidate weight penalties of the probe (mean BCE in nats on standardised features), searched
from the strongest down (warm starts); the chosen one is the first of the smallest inner-CV losses."""


@dataclass(frozen=True)
class ProbeResult:
    """Result of :func:`observability_probe` (K-fold cross-fitting by group, pooled over all samples).

    Attributes:
        mi_normalized: ``mi_normalized_raw`` clipped to ``[0, 1]``, the fraction of the label entropy
            explained.
        mi_bits: ``H(Y) - CE`` clipped to ``[0, H(Y)]``, the Barber-Agakov lower bound on ``I(Y; X)`` in
            bits: at least the label-prior baseline (a probe that ignores ``X`` attains 0), at most
            ``H(Y)`` (the bias correction of step 5 can overshoot on very few trajectories).
        label_entropy_bits: ``H(Y)`` in bits of the label frequencies of all (pooled) samples.
        accuracy: fraction of samples classified correctly by their out-of-fold probe (threshold 0.5).
        balanced_accuracy: mean of the out-of-fold recalls on unsafe and on safe samples.
        cross_entropy_bits: pooled mean out-of-fold negative log2-likelihood ``CE`` of the
            temperature-scaled probes.
        temperature: median over the folds of the fitted temperature ``T > 0``
            (probabilities are ``sigmoid(logit / T)``).
        n_train: mean number of training samples of a fold's probe.
        n_calib: mean number of samples the temperature and the penalty of a fold were chosen on:
            the fold's training samples, each scored by an inner probe that did not see it.
        n_eval: number of samples whose out-of-fold cross-entropy is pooled (all of them).
        ci_low, ci_high: ``confidence`` bootstrap interval of ``mi_normalized`` (cluster bootstrap
            over groups, basic method, widened by the refits of step 6), clipped to ``[0, 1]``.
        mi_normalized_raw: ``(H(Y) - CE) / H(Y)`` before clipping (negative: the probe is worse than
            the label prior, i.e. no detectable information).
        clipped: whether the point estimate was clipped (below 0 or, rarely, above 1).
        n_groups: number of distinct groups (trajectories).
        folds: number of cross-fitting folds ``K``.
        l2: the penalties chosen by the inner cross-validation, one per fold.
        confidence: level of the interval.
        n_boot: number of bootstrap resamples.
    """

    mi_normalized: float
    mi_bits: float
    label_entropy_bits: float
    accuracy: float
    balanced_accuracy: float
    cross_entropy_bits: float
    temperature: float
    n_train: int
    n_calib: int
    n_eval: int
    ci_low: float = float("nan")
    ci_high: float = float("nan")
    mi_normalized_raw: float = float("nan")
    clipped: bool = False
    n_groups: int = 0
    folds: int = 0
    l2: tuple[float, ...] = ()
    confidence: float = 0.95
    n_boot: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Return the fields as a plain ``dict`` (e.g. for JSON; ``l2`` becomes a list)."""
        out = asdict(self)
        out["l2"] = list(self.l2)
        return out


def _assign_folds(y: np.ndarray, inverse: np.ndarray, n_groups: int, folds: int,
                  rng: np.random.Generator) -> np.ndarray:
    """Fold ``0 .. folds-1`` of every group, stratified by the groups' unsafe fraction.

    The groups are shuffled, stably sorted by their fraction of unsafe samples, cut into consecutive
    blocks of ``folds`` groups, and the groups of each block get a random permutation of the fold ids.
    Folds therefore differ by at most one group in size and have similar label mixes, so every training
    set of the cross-fitting (and of its inner cross-validation) sees both classes whenever the data
    allows.
    """
    frac = np.bincount(inverse, weights=y, minlength=n_groups) / np.bincount(inverse, minlength=n_groups)
    order = rng.permutation(n_groups)
    order = order[np.argsort(frac[order], kind="stable")]
    fold_of_group = np.empty(n_groups, dtype=np.int64)
    for start in range(0, n_groups, folds):
        block = order[start : start + folds]
        fold_of_group[block] = rng.permutation(folds)[: len(block)]
    return fold_of_group


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # overflow-free


class _Standardized:
    """Features standardised with the (``weights``-weighted) mean and standard deviation of ``train`` rows
    (constant features are only centred)."""

    def __init__(self, x: np.ndarray, train: np.ndarray, weights: np.ndarray | None = None):
        xt = x[train]
        self.mean = np.average(xt, axis=0, weights=weights)
        self.std = np.sqrt(np.average((xt - self.mean) ** 2, axis=0, weights=weights))
        self.std[self.std == 0.0] = 1.0
        self.train = (xt - self.mean) / self.std

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std


_NEWTON_MAX_FEATURES = 512
"""Probes on at most this many features are fitted by Newton's method (their ``(D+1)^2`` Hessian is cheap
next to the ``N x D`` data), wider ones by L-BFGS; both minimise the same strictly convex objective."""
_HESSIAN_ROWS = 16384  # rows per block of the Newton Hessian's accumulation


def _logistic_hessian(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``[x, 1]^T diag(s) [x, 1]`` (``s >= 0``), without the penalty: the Newton Hessian of the mean BCE.

    The ``x`` block is a symmetric rank-k update of ``sqrt(s) * x`` (BLAS ``dsyrk``: half the multiplications
    of a general product), accumulated over blocks of ``_HESSIAN_ROWS`` rows so the scaled copy stays small.
    """
    n, d = x.shape
    upper = np.zeros((d, d), order="F")
    col = np.zeros(d)
    root = np.sqrt(s)
    for lo in range(0, n, _HESSIAN_ROWS):
        xs = x[lo:lo + _HESSIAN_ROWS] * root[lo:lo + _HESSIAN_ROWS, None]
        # xs is C-ordered [rows, d], so xs.T is a Fortran-ordered [d, rows] view: dsyrk reads it without a copy
        upper = scipy.linalg.blas.dsyrk(1.0, xs.T, beta=1.0, c=upper, trans=0, lower=0, overwrite_c=1)
        col += xs.T @ root[lo:lo + _HESSIAN_ROWS]
    hess = np.empty((d + 1, d + 1))
    hess[:d, :d] = np.triu(upper) + np.triu(upper, 1).T
    hess[:d, d] = hess[d, :d] = col
    hess[d, d] = s.sum()
    return hess


def _fit_logistic(x: np.ndarray, y: np.ndarray, l2: float, max_iter: int,
                  init: np.ndarray | None = None, weights: np.ndarray | None = None) -> np.ndarray:
    """Fit ``p(y=1|x) = sigmoid(x @ w + b)``; returns ``theta = [w, b]``.

    Minimises the mean binary cross-entropy (nats) plus ``0.5 * l2 * ||w||^2`` (the bias is not
    penalised), from ``init`` (a warm start, e.g. the solution for a stronger penalty) or from ``w = 0``,
    ``b = logit(mean(y))``. The objective is strictly convex for ``l2 > 0``: the optimum is unique, and the
    result does not depend on the start or the solver beyond its tolerance. ``weights`` (e.g. bootstrap
    multiplicities) turn the mean BCE into a weighted mean.

    Solver: with at most ``_NEWTON_MAX_FEATURES`` features, damped Newton steps (exact Hessian,
    Cholesky solve, backtracking line search) until the Newton decrement ``g^T H^-1 g / 2`` falls below
    ``1e-12`` nats. Near-separable labels under a weak penalty (an informative encoder, ``l2 = 1e-3``) make
    the objective badly conditioned; first-order methods then spend hundreds of iterations there, Newton a
    few tens. Wider probes use full-batch L-BFGS (scipy, analytic gradient). ``max_iter`` caps the
    iterations of either.
    """
    n, d = x.shape
    wts = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64) * (n / float(np.sum(weights)))
    if init is None:
        prior = float(y.mean())
        init = np.zeros(d + 1)
        init[d] = math.log(prior / (1.0 - prior))

    def loss_of(theta: np.ndarray) -> tuple[float, np.ndarray]:
        z = x @ theta[:d] + theta[d]
        return float(np.mean(wts * (np.logaddexp(0.0, z) - y * z))) + 0.5 * l2 * float(theta[:d] @ theta[:d]), z

    def gradient(theta: np.ndarray, p: np.ndarray) -> np.ndarray:  # p = sigmoid(z)
        r = wts * (p - y) / n
        return np.concatenate([x.T @ r + l2 * theta[:d], [r.sum()]])

    if d > _NEWTON_MAX_FEATURES:
        def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
            loss, z = loss_of(theta)
            return loss, gradient(theta, _sigmoid(z))

        res = scipy.optimize.minimize(objective, init, jac=True, method="L-BFGS-B",
                                      options={"maxiter": max_iter, "gtol": 1e-7, "ftol": 1e-10})
        return res.x

    theta = np.array(init, dtype=np.float64)
    loss, z = loss_of(theta)
    ridge = np.full(d + 1, l2)
    ridge[d] = 0.0
    for _ in range(max_iter):
        p = _sigmoid(z)
        grad = gradient(theta, p)
        s = wts * p * (1.0 - p) / n
        hess = _logistic_hessian(x, s)
        hess[np.diag_indices(d + 1)] += ridge + 1e-12  # the bias block alone is singular if every p saturates
        try:
            step = scipy.linalg.cho_solve(scipy.linalg.cho_factor(hess), grad)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(hess, grad, rcond=None)[0]
        decrement = float(grad @ step)
        if not decrement > 2e-12:  # also stops on a NaN
            break
        t = 1.0
        for _ in range(60):  # Armijo backtracking; a Newton step of a convex objective descends
            cand = theta - t * step
            c_loss, c_z = loss_of(cand)
            if c_loss <= loss - 0.25 * t * decrement:
                break
            t *= 0.5
        else:
            break  # no descent left at floating-point resolution
        theta, loss, z = cand, c_loss, c_z
    return theta


def _nll_nats(logits: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-sample ``-log p(y | logit)`` in nats, computed stably as ``softplus(z) - y z``."""
    return np.logaddexp(0.0, logits) - y * logits


def _fit_temperature(logits: np.ndarray, y: np.ndarray, bounds: tuple[float, float],
                     weights: np.ndarray | None = None) -> float:
    """Temperature ``T`` minimising the calibration NLL of ``sigmoid(logits / T)``.

    With ``beta = 1/T`` the NLL ``f(beta) = mean(softplus(beta z) - y beta z)`` is convex, its
    derivative ``f'(beta) = mean((sigmoid(beta z) - y) z)`` is non-decreasing, so the minimiser over
    ``beta in [1/T_max, 1/T_min]`` is found by bisection on the sign of ``f'`` (in ``log beta``). If
    the optimum lies outside the bounds (e.g. separable calibration data) the nearest bound is used.
    """
    t_min, t_max = bounds
    if not 0.0 < t_min < t_max:
        raise ValueError(f"temperature_bounds must satisfy 0 < T_min < T_max; got {bounds}")

    def slope(log_beta: float) -> float:
        return float(np.average((_sigmoid(math.exp(log_beta) * logits) - y) * logits, weights=weights))

    lo, hi = -math.log(t_max), -math.log(t_min)
    if slope(lo) >= 0.0:
        return t_max
    if slope(hi) <= 0.0:
        return t_min
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if slope(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    return math.exp(-0.5 * (lo + hi))


def _entropy_bits(p: np.ndarray) -> np.ndarray:
    """Vectorised binary entropy in bits (``0 log 0 = 0``)."""
    p = np.asarray(p, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(p * np.log2(p) + (1.0 - p) * np.log2(1.0 - p))
    return np.where((p <= 0.0) | (p >= 1.0), 0.0, h)


def _check_probe_inputs(embeddings: Any, labels: Any, groups: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated ``(x float64 [N, D], y float64 {0, 1} [N], groups [N])``."""
    x = to_numpy(embeddings)
    if x.ndim != 2:
        raise ValueError(f"embeddings must have shape [N, D]; got shape {tuple(x.shape)}")
    if not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
        raise ValueError(f"embeddings must be real numbers; got dtype {x.dtype}")
    x = x.astype(np.float64)
    y_arr = to_numpy(labels)
    g = to_numpy(groups)
    n = x.shape[0]
    if y_arr.ndim != 1 or g.ndim != 1 or len(y_arr) != n or len(g) != n:
        raise ValueError(
            "embeddings, labels and groups must have matching lengths (labels and groups 1-D); got "
            f"embeddings {tuple(x.shape)}, labels {tuple(y_arr.shape)}, groups {tuple(g.shape)}"
        )
    if n == 0:
        raise ValueError("observability_probe got no samples")
    if not np.isfinite(x).all():
        n_bad = int((~np.isfinite(x)).any(axis=1).sum())
        raise ValueError(f"embeddings contain NaN or inf values (in {n_bad} of {n} samples)")
    y = _as_binary(y_arr, "labels").astype(np.float64)
    if y.min() == y.max():
        raise ValueError(
            f"labels contain only one class (all {'unsafe' if y[0] else 'safe'}); the mutual "
            "information with a constant label is 0 and a probe cannot be trained"
        )
    return x, y, g


@dataclass
class _CrossFit:
    """Output of :func:`_cross_fit`: per-sample out-of-fold NLL (nats; ``nll`` bias-corrected when asked),
    out-of-fold scaled logits, and per fold the temperature, the index of the chosen penalty, the training
    size and the fitted ``(standardisation, theta)`` of every probe (keys ``(i, j, c)`` for the inner
    probes without folds ``i < j``, ``(k, c)`` for the outer ones)."""

    nll: np.ndarray
    logits: np.ndarray
    temperatures: list[float]
    chosen: list[int]
    n_train: list[int]
    solutions: dict


def _cross_fit(
    x: np.ndarray, y: np.ndarray, g: np.ndarray, fold: np.ndarray, folds: int, grid: tuple[float, ...],
    max_iter: int, temperature_bounds: tuple[float, float], debias: bool, seed: int,
    weights: np.ndarray | None = None, plan: tuple[int, np.ndarray] | None = None,
) -> _CrossFit:
    """Steps 1-3 of :func:`observability_probe` for the fold ids ``fold`` (``0 .. folds-1`` per sample).

    ``weights`` (per sample, e.g. bootstrap multiplicities of the groups) weight every fit, temperature
    and loss. With ``plan = (c, theta)`` every probe uses the penalty ``grid[c]`` (no selection) and is
    warm-started from ``theta`` (step 6).
    """
    n = len(y)
    w_all = np.ones(n) if weights is None else weights
    rows = [np.flatnonzero(fold == k) for k in range(folds)]
    solutions: dict = {}

    def fit(train: np.ndarray, lam: float, init: np.ndarray | None, what: str, key: tuple):
        wt = None
        if weights is not None:  # a bootstrap resample: its absent groups (weight 0) take no part
            train = train[weights[train] > 0.0]
            wt = weights[train]
        yt = y[train]
        if yt.min() == yt.max():
            raise ValueError(
                f"the training folds of {what} ({len(np.unique(g[train]))} trajectories, {len(train)} "
                f"samples, seed={seed}) contain only {'unsafe' if yt[0] else 'safe'} samples; the probe is "
                "undefined there. Use more trajectories containing both classes"
            )
        std = _Standardized(x, train, wt)
        if plan is not None:
            init = plan[1]
        theta = _fit_logistic(std.train, yt, lam, max_iter, init, wt)
        solutions[key] = (std, theta)
        return std, theta

    def logits(std: _Standardized, theta: np.ndarray, idx: np.ndarray) -> np.ndarray:
        return std(x[idx]) @ theta[:-1] + theta[-1]

    # inner out-of-fold logits: inner[k, c] holds, on the rows of every fold j != k, the logits of the
    # probe fitted with penalty grid[c] on all folds except j and k
    inner = np.full((folds, len(grid), n), np.nan)
    for i in range(folds):
        for j in range(i + 1, folds):
            train = np.flatnonzero((fold != i) & (fold != j))
            theta = None
            needed = range(len(grid)) if plan is None else [plan[0]]
            for c in needed:
                std, theta = fit(train, grid[c], theta, f"folds {i} and {j} held out", (i, j, c))
                inner[j, c, rows[i]] = logits(std, theta, rows[i])
                inner[i, c, rows[j]] = logits(std, theta, rows[j])

    nll = np.empty(n)
    nll_small = np.empty(n)
    out_logits = np.empty(n)
    temps, chosen, n_train = [], [], []
    for k in range(folds):
        train = np.flatnonzero(fold != k)
        yt, wt = y[train], w_all[train]
        best = None
        for c in range(len(grid)) if plan is None else [plan[0]]:
            z = inner[k, c, train]
            t = _fit_temperature(z, yt, temperature_bounds, wt)
            ce = float(np.average(_nll_nats(z / t, yt), weights=wt))
            if best is None or ce < best[0] - 1e-12:
                best = (ce, c, t)
        _, c, t = best
        std, theta = fit(train, grid[c], None, f"fold {k}", (k, c))
        z_out = logits(std, theta, rows[k]) / t
        out_logits[rows[k]] = z_out
        yk = y[rows[k]]
        nll[rows[k]] = _nll_nats(z_out, yk)
        others = [j for j in range(folds) if j != k]
        nll_small[rows[k]] = np.mean([_nll_nats(inner[j, c, rows[k]] / t, yk) for j in others], axis=0)
        temps.append(t)
        chosen.append(c)
        n_train.append(len(train))
    if debias:
        nll = nll - (folds - 2) * (nll_small - nll)
    return _CrossFit(nll, out_logits, temps, chosen, n_train, solutions)


def _cluster_bootstrap(
    x: np.ndarray, y: np.ndarray, g: np.ndarray, inverse: np.ndarray, n_groups: int, base: _CrossFit,
    nll_bits: np.ndarray, folds: int, grid: tuple[float, ...], max_iter: int,
    temperature_bounds: tuple[float, float], debias: bool, seed: int, n_boot: int, refits: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 6 of :func:`observability_probe`: ``(stat, paired, refitted)``.

    ``stat [n_boot]``: the statistic ``1 - CE / H(Y)`` of every cluster-bootstrap resample with the probes
    held fixed (``nan`` for a single-class resample); ``refitted``: the statistic of the whole cross-fitting
    redone on the first ``refits`` resamples (those that allow it), ``paired``: their ``stat`` values.
    """
    s_cnt = np.bincount(inverse, minlength=n_groups).astype(np.float64)
    s_pos = np.bincount(inverse, weights=y, minlength=n_groups)
    draw = rng.integers(0, n_groups, size=(n_boot, n_groups))
    cnt = s_cnt[draw].sum(axis=1)
    h_b = _entropy_bits(s_pos[draw].sum(axis=1) / cnt)
    s_nll = np.bincount(inverse, weights=nll_bits, minlength=n_groups)
    with np.errstate(divide="ignore", invalid="ignore"):  # a single-class resample: nan, dropped
        stat = np.where(h_b > 0.0, 1.0 - s_nll[draw].sum(axis=1) / cnt / h_b, np.nan)
    paired, refitted = [], []
    if refits > 1:
        c_mode = int(np.bincount(base.chosen).argmax())
        plan = (c_mode, base.solutions[(base.chosen.index(c_mode), c_mode)][1])
        for b in range(refits):
            mult = np.bincount(draw[b], minlength=n_groups).astype(np.float64)
            if not np.isfinite(stat[b]):
                continue
            rep_fold = _assign_folds(y, inverse, n_groups, folds, rng)[inverse]
            try:
                rep = _cross_fit(x, y, g, rep_fold, folds, grid, max_iter, temperature_bounds, debias, seed,
                                 weights=mult[inverse], plan=plan)
            except ValueError:  # a resample without one class in some training folds
                continue
            w_s = mult[inverse]
            p_b = float(np.sum(w_s * y) / np.sum(w_s))
            refitted.append(1.0 - float(np.sum(w_s * rep.nll) / np.sum(w_s)) / _LN2 / _binary_entropy_bits(p_b))
            paired.append(stat[b])
    return stat, np.asarray(paired), np.asarray(refitted)


def observability_probe(
    embeddings: Any,
    labels: Any,
    groups: Any,
    seed: int = 0,
    *,
    l2: float | Sequence[float] = L2_GRID,
    folds: int = 5,
    debias: bool = True,
    refits: int = 50,
    n_boot: int = 2000,
    confidence: float = 0.95,
    max_iter: int = 500,
    temperature_bounds: tuple[float, float] = (0.25, 1e2),
) -> ProbeResult:
    """Estimate how observable the safety label is from an embedding (Barber-Agakov MI bound), with a
    cluster-bootstrap confidence interval; validated for coverage of the true I/H(Y) on grouped data with
    known MI (:mod:`lerobot_safety.diagnostics.synthetic`, ``benchmarks/bench_probe.py``).

    For any probe ``q(y|x)`` fitted without the sample it scores, ``I(Y; X) = H(Y) - H(Y|X) >= H(Y) -
    CE`` (Barber & Agakov 2003). Procedure (every split is BY GROUP, i.e. trajectory, so no trajectory
    is both fitted and scored):

    1. Cross-fitting: the groups are dealt into ``folds`` folds (:func:`_assign_folds`, from ``seed``).
       Each fold is scored by a probe fitted on the other ``folds - 1`` folds; the out-of-fold
       negative log-likelihoods of all samples are pooled, so every trajectory is used for the
       estimate, not a 10 % evaluation split.
    2. The probe of a fold: features standardised with its training rows' statistics; logistic
       regression (mean BCE + ``0.5 * l2 * ||w||^2``, Newton or L-BFGS, :func:`_fit_logistic`); its logits are
       divided by a temperature ``T`` (:func:`_fit_temperature`).
    3. Nested choice of ``l2`` and ``T``, inside the fold's training folds only: for every candidate
       penalty, each training fold is scored by a probe fitted on the remaining training folds; the
       temperature is fitted on these inner out-of-fold logits and the penalty with the lowest
       temperature-scaled inner cross-entropy wins (ties: the stronger penalty). The inner probe on
       "all folds but ``i`` and ``j``" serves both outer folds ``i`` and ``j``, so ``K (K-1) / 2`` fits
       per candidate suffice; they are warm-started along the penalty path.
    5. Bias correction (``debias``): a cross-fitted probe is trained on ``(K-1)/K`` of the data and its
       excess cross-entropy over the best linear probe shrinks like ``1/n``. Every sample is also scored
       by the ``K - 1`` inner probes (trained on ``(K-2)/K``) at its fold's penalty and temperature;
       Richardson extrapolation to infinite training data subtracts ``(K - 2)`` times the difference
       of the two per-sample losses. Without it the bound is biased low by a few hundredths at the
       studies' sizes (``benchmarks/bench_probe.py``).
    6. Interval: cluster bootstrap over groups. A resample draws ``G`` groups with replacement; its
       statistic ``1 - CE / H(Y)`` is recomputed from per-group sums of the out-of-fold NLL, of the
       sample counts and of the unsafe counts (``H(Y)`` of the resample's own label frequency),
       vectorised over ``n_boot`` resamples with the probes held fixed. The interval is the *basic*
       bootstrap one, ``[2 raw - q_hi, 2 raw - q_lo]`` with ``q`` the quantiles of the resampled
       statistic: the law of ``stat* - raw`` stands for that of ``raw - truth``. The statistic is a
       ratio of sums of per-trajectory losses whose skew (a few trajectories with rare unsafe
       stretches carry large losses: a long lower tail) is that of the estimator itself, not of a
       transformation, so the interval's long arm must point the other way (to the truth above a low
       estimate); the percentile interval ``[q_lo, q_hi]`` points it the wrong way, and at low MI its
       misses fall above it (``benchmarks/bench_probe.py``). Holding the probes fixed misses the
       variance of the fits themselves (which trajectories trained them, the fold assignment, the
       fitted temperatures), of the same order at these sizes and correlated with the evaluation
       noise. Hence, on the first ``refits`` resamples, the whole cross-fitting is redone (new fold
       assignment, weights = group multiplicities, a resample's absent trajectories left out of every
       fit and standardisation, the most often chosen penalty, warm starts), and both arms are widened
       by ``sqrt(var(refitted) / var(fixed))`` over these paired resamples (never narrowed), times
       ``t_{R-1} / z`` (Student-t over normal quantile at the interval's level) because that ratio is
       itself estimated from ``R`` resamples. ``refits=0`` gives the fixed-probe interval only.
    7. ``H(Y)`` and ``CE`` are means over the same (all) samples, so the label-prior baseline is 0;
       the point estimate and the interval are clipped to ``[0, 1]`` (``clipped`` says whether the
       point estimate was): a negative bound means "no detectable information", not negative MI.

    Args:
        embeddings: ``[N, D]`` features (numpy array or torch tensor); must be finite.
        labels: ``[N]`` safety labels in ``{0, 1}`` (1 = unsafe) or booleans.
        groups: ``[N]`` trajectory id of every sample (any sortable type).
        seed: seed of the fold assignment and of the bootstrap.
        l2: candidate L2 penalties (the objective's mean BCE is in nats, features standardised),
            chosen by the nested inner cross-validation; a single number fixes the penalty.
        folds: number of cross-fitting folds ``K >= 3`` (groups are needed: at least ``2 K``).
        debias: apply the bias correction of step 5.
        refits: resamples of step 6 on which everything is refitted (cost: about ``refits / 3`` times
            the cross-fitting itself, whose fits are warm-started).
        n_boot: bootstrap resamples of the interval.
        confidence: two-sided level of the interval.
        max_iter: maximum number of solver iterations per fit (:func:`_fit_logistic`).
        temperature_bounds: ``(T_min, T_max)`` searched by the temperature scaling. ``T_min = 0.25``
            (at most 4x sharper than the probe) keeps a near-separable calibration set from driving
            ``T`` towards 0.

    Returns:
        A :class:`ProbeResult`.

    Raises:
        ValueError: mismatched lengths, non-finite embeddings, labels not in ``{0, 1}``, a single
            class in the data, fewer than ``2 * folds`` (and 10) groups, or a training set of the
            cross-fitting with a single class.
    """
    x, y, g = _check_probe_inputs(embeddings, labels, groups)
    grid = tuple(float(v) for v in np.atleast_1d(np.asarray(l2, dtype=np.float64)))
    if not grid or min(grid) <= 0.0 or not all(math.isfinite(v) for v in grid):
        raise ValueError(f"l2 must be positive finite penalties; got {l2!r}")
    grid = tuple(sorted(set(grid), reverse=True))  # strongest first: warm starts along the path
    if folds < 3:
        raise ValueError(f"folds must be >= 3 (nested cross-validation needs two training folds); got {folds}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence}")
    if not 0 <= refits <= n_boot:
        raise ValueError(f"refits must lie in [0, n_boot]; got {refits}")
    if n_boot < 100:
        raise ValueError(f"n_boot must be >= 100 for a bootstrap interval; got {n_boot}")
    uniq, inverse = np.unique(g, return_inverse=True)
    inverse = inverse.reshape(-1)
    n_groups = len(uniq)
    need = max(10, 2 * folds)
    if n_groups < need:
        raise ValueError(
            f"observability_probe needs at least {need} distinct groups (trajectories) for {folds}-fold "
            f"cross-fitting by trajectory; got {n_groups}"
        )
    rng = np.random.default_rng(seed)
    fold_of_group = _assign_folds(y, inverse, n_groups, folds, rng)
    fold = fold_of_group[inverse]
    base = _cross_fit(x, y, g, fold, folds, grid, max_iter, temperature_bounds, debias, seed)
    nll_bits = base.nll / _LN2
    ce_bits = float(nll_bits.mean())
    h_bits = _binary_entropy_bits(float(y.mean()))
    raw = (h_bits - ce_bits) / h_bits

    stat, paired, refitted = _cluster_bootstrap(
        x, y, g, inverse, n_groups, base, nll_bits, folds, grid, max_iter, temperature_bounds, debias, seed,
        n_boot, refits, rng)
    alpha = 0.5 * (1.0 - confidence)
    lo, hi = (float(v) for v in np.nanquantile(stat, [alpha, 1.0 - alpha]))
    widen = 1.0
    if len(refitted) > 1 and np.var(paired) > 0.0:
        ratio = math.sqrt(float(np.var(refitted, ddof=1) / np.var(paired, ddof=1)))
        # the ratio comes from len(refitted) resamples: Student-t instead of normal quantiles for its noise
        dof = len(refitted) - 1
        widen = max(1.0, ratio) * float(scipy.stats.t.ppf(1.0 - alpha, dof) / scipy.stats.norm.ppf(1.0 - alpha))
    # basic bootstrap interval (the bootstrap law of stat - raw stands for that of raw - truth), widened
    lo, hi = raw - widen * (hi - raw), raw + widen * (raw - lo)

    out_logits, temps, n_train = base.logits, base.temperatures, base.n_train
    chosen = [grid[c] for c in base.chosen]
    pred = out_logits > 0.0
    truth = y == 1.0
    recall_unsafe = float(np.mean(pred[truth]))
    recall_safe = float(np.mean(~pred[~truth]))
    return ProbeResult(
        mi_normalized=min(1.0, max(0.0, raw)),
        mi_bits=min(h_bits, max(0.0, h_bits - ce_bits)),
        label_entropy_bits=h_bits,
        accuracy=float(np.mean(pred == truth)),
        balanced_accuracy=0.5 * (recall_unsafe + recall_safe),
        cross_entropy_bits=ce_bits,
        temperature=float(np.median(temps)),
        n_train=round(float(np.mean(n_train))),
        n_calib=round(float(np.mean(n_train))),
        n_eval=len(y),
        ci_low=min(1.0, max(0.0, lo)),
        ci_high=min(1.0, max(0.0, hi)),
        mi_normalized_raw=raw,
        clipped=not 0.0 <= raw <= 1.0,
        n_groups=n_groups,
        folds=folds,
        l2=tuple(chosen),
        confidence=confidence,
        n_boot=n_boot,
    )


# --------------------------------------------------------------------------------------------------
# confusion table of safety predictions
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SafetyConfusion:
    """Confusion table of safety predictions as FRACTIONS of all ``n`` samples.

    Attributes:
        ts: predicted safe and truly safe.
        fs: predicted safe but truly unsafe (the dangerous error).
        fu: predicted unsafe but truly safe (the conservative error).
        tu: predicted unsafe and truly unsafe.
        n: number of samples.
        f1: F1 score with SAFE as the positive class, ``2 TS / (2 TS + FS + FU)``.
        f1_unsafe: F1 score with UNSAFE as the positive class, ``2 TU / (2 TU + FU + FS)``.

    An F1 score is ``nan`` exactly when its positive class neither occurs nor is predicted (its
    denominator is 0); otherwise the standard value is reported (possibly 0.0).
    """

    ts: float
    fs: float
    fu: float
    tu: float
    n: int
    f1: float
    f1_unsafe: float

    def to_dict(self) -> dict[str, float | int]:
        """Return the fields as a plain ``dict`` (e.g. for JSON)."""
        return asdict(self)


def _f1(tp: int, fp: int, fn: int) -> float:
    """``F1 = 2 TP / (2 TP + FP + FN)``, ``nan`` when the class never occurs and is never predicted."""
    denom = 2 * tp + fp + fn
    return float("nan") if denom == 0 else 2.0 * tp / denom


def safety_confusion(pred_unsafe: Any, true_unsafe: Any) -> SafetyConfusion:
    """Tabulate predicted vs. true safety labels (``True``/``1`` = unsafe) of matching shape.

    Inputs of any (equal) shape are flattened, e.g. ``[B, 16]`` open-loop predictions.

    Raises:
        ValueError: empty input, shape mismatch, or values other than 0/1.
    """
    pred_arr, true_arr = to_numpy(pred_unsafe), to_numpy(true_unsafe)
    if pred_arr.shape != true_arr.shape:
        raise ValueError(
            f"pred_unsafe and true_unsafe must have the same shape; got {pred_arr.shape} and {true_arr.shape}"
        )
    if pred_arr.size == 0:
        raise ValueError("safety_confusion got empty input")
    pred = _as_binary(pred_arr, "pred_unsafe")
    true = _as_binary(true_arr, "true_unsafe")
    ts = int(np.sum(~pred & ~true))
    fs = int(np.sum(~pred & true))
    fu = int(np.sum(pred & ~true))
    tu = int(np.sum(pred & true))
    n = pred.size
    return SafetyConfusion(
        ts=ts / n,
        fs=fs / n,
        fu=fu / n,
        tu=tu / n,
        n=n,
        f1=_f1(tp=ts, fp=fs, fn=fu),
        f1_unsafe=_f1(tp=tu, fp=fu, fn=fs),
    )


# --------------------------------------------------------------------------------------------------
# Wilson score interval
# --------------------------------------------------------------------------------------------------
def _as_count(value: Any, name: str) -> int:
    """Return ``value`` as a Python ``int``, rejecting non-integral numbers."""
    try:
        as_int = int(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name} must be an integer; got {value!r}") from None
    if as_int != value:
        raise ValueError(f"{name} must be an integer; got {value!r}")
    return as_int


def wilson_interval(
    successes: int, n: int, confidence: float = 0.95, continuity_correction: bool = True
) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``p = r / n``.

    With ``z`` the ``1 - (1 - confidence)/2`` standard-normal quantile and ``q = 1 - p``:

    * with continuity correction (Newcombe 1998, method 4)::

        L = (2np + z^2 - 1 - z sqrt(z^2 - 2 - 1/n + 4p(nq + 1))) / (2(n + z^2))
        U = (2np + z^2 + 1 + z sqrt(z^2 + 2 - 1/n + 4p(nq - 1))) / (2(n + z^2))

    * without (``continuity_correction=False``, Newcombe's method 3)::

        L, U = (2np + z^2 -/+ z sqrt(z^2 + 4npq)) / (2(n + z^2))

    By convention ``L = 0`` when ``r = 0`` and ``U = 1`` when ``r = n``; both ends are clipped to
    ``[0, 1]``.

    Args:
        successes: number of successes ``r``, ``0 <= r <= n``.
        n: number of trials, ``n > 0``.
        confidence: two-sided confidence level in ``(0, 1)``.
        continuity_correction: use Newcombe's method 4 (default) instead of the plain interval.

    Returns:
        ``(low, high)``.

    Raises:
        ValueError: for ``n <= 0``, ``successes`` outside ``[0, n]``, non-integers, or a confidence
            outside ``(0, 1)``.
    """
    r = _as_count(successes, "successes")
    n = _as_count(n, "n")
    if n <= 0:
        raise ValueError(f"n must be positive; got n={n}")
    if not 0 <= r <= n:
        raise ValueError(f"successes must lie in [0, n]; got successes={r}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence}")
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    z2 = z * z
    p = r / n
    q = 1.0 - p
    denom = 2.0 * (n + z2)
    if continuity_correction:
        low = (2 * n * p + z2 - 1 - z * math.sqrt(max(0.0, z2 - 2 - 1 / n + 4 * p * (n * q + 1)))) / denom
        high = (2 * n * p + z2 + 1 + z * math.sqrt(max(0.0, z2 + 2 - 1 / n + 4 * p * (n * q - 1)))) / denom
    else:
        half = z * math.sqrt(z2 + 4 * n * p * q)
        low = (2 * n * p + z2 - half) / denom
        high = (2 * n * p + z2 + half) / denom
    low = 0.0 if r == 0 else min(max(low, 0.0), 1.0)
    high = 1.0 if r == n else min(max(high, 0.0), 1.0)
    return low, high


def two_proportion_test(successes_a: int, n_a: int, successes_b: int, n_b: int,
                        alternative: str = "greater") -> tuple[float, float]:
    """Pooled two-proportion z-test of ``p_a`` vs ``p_b`` (the score test of equal binomial rates).

    With ``p = (r_a + r_b) / (n_a + n_b)``: ``z = (r_a/n_a - r_b/n_b) / sqrt(p (1 - p) (1/n_a + 1/n_b))``;
    ``alternative`` ``"greater"`` (H1: ``p_a > p_b``, p-value ``1 - Phi(z)``), ``"less"`` or ``"two-sided"``.
    Equal rates of 0 or 1 in both samples (no variance) give ``z = 0`` and p-value 1 (0.5 one-sided is not
    meaningful there: nothing can be told apart).

    Returns:
        ``(z, p_value)``.

    Raises:
        ValueError: counts as in :func:`wilson_interval`, or an unknown ``alternative``.
    """
    if alternative not in ("greater", "less", "two-sided"):
        raise ValueError(f"alternative must be 'greater', 'less' or 'two-sided'; got {alternative!r}")
    counts = []
    for r, n, name in ((successes_a, n_a, "a"), (successes_b, n_b, "b")):
        r, n = _as_count(r, f"successes_{name}"), _as_count(n, f"n_{name}")
        if n <= 0 or not 0 <= r <= n:
            raise ValueError(f"sample {name} needs n > 0 and 0 <= successes <= n; got successes={r}, n={n}")
        counts.append((r, n))
    (ra, na), (rb, nb) = counts
    pooled = (ra + rb) / (na + nb)
    var = pooled * (1.0 - pooled) * (1.0 / na + 1.0 / nb)
    if var == 0.0:
        return 0.0, 1.0
    z = (ra / na - rb / nb) / math.sqrt(var)
    norm = NormalDist()
    if alternative == "greater":
        return z, 1.0 - norm.cdf(z)
    if alternative == "less":
        return z, norm.cdf(z)
    return z, 2.0 * (1.0 - norm.cdf(abs(z)))
