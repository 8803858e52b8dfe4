"""Statistics for the diagnostics of safe latent world models.

Three tools live here:

* :func:`observability_probe` -- how much information an embedding carries about the safety label,
  measured as a Barber-Agakov lower bound on the mutual information ``I(Y; X)`` obtained from a
  temperature-scaled linear probe.
* :func:`safety_confusion` -- the TS / FS / FU / TU table of open-loop safety predictions and F1.
* :func:`wilson_interval` -- Wilson score interval for a binomial rate, with Newcombe's (1998)
  continuity correction (his method 4) by default.

Label convention everywhere: ``1`` (or ``True``) means *unsafe*, ``0`` (``False``) means *safe*.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any

import numpy as np
import torch

__all__ = [
    "ProbeResult",
    "SafetyConfusion",
    "observability_probe",
    "safety_confusion",
    "to_numpy",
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
@dataclass(frozen=True)
class ProbeResult:
    """Result of :func:`observability_probe`; every metric is measured on the evaluation split.

    Attributes:
        mi_normalized: ``mi_bits / label_entropy_bits``, the fraction of the label entropy explained.
        mi_bits: Barber-Agakov lower bound ``H(Y) - CE`` on ``I(Y; X)`` in bits. Reported raw: it can
            be slightly negative when the features carry no information (the probe then pays a small
            price for its fitted parameters).
        label_entropy_bits: ``H(Y)`` in bits of the label frequencies on the evaluation split.
        accuracy: fraction of evaluation samples classified correctly (threshold 0.5).
        balanced_accuracy: mean of the recall on unsafe samples and the recall on safe samples.
        cross_entropy_bits: mean negative log2-likelihood of the temperature-scaled probe.
        temperature: the fitted temperature ``T > 0`` (probabilities are ``sigmoid(logit / T)``).
        n_train, n_calib, n_eval: number of samples in each split.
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

    def to_dict(self) -> dict[str, float | int]:
        """Return the fields as a plain ``dict`` (e.g. for JSON)."""
        return asdict(self)


def _split_groups(
    groups: np.ndarray, seed: int, fractions: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split sample indices into train / calibration / evaluation BY GROUP (trajectory).

    The sorted distinct group ids are permuted with ``numpy.random.default_rng(seed)``; the last
    ``round(f_eval * G)`` groups (at least one) form the evaluation split, the
    ``round(f_calib * G)`` (at least one) before them the calibration split, the rest the training
    split. The fractions therefore refer to trajectories, not to samples.
    """
    uniq, inverse = np.unique(groups, return_inverse=True)
    n_groups = len(uniq)
    if n_groups < 10:
        raise ValueError(
            f"observability_probe needs at least 10 distinct groups (trajectories) for an 80/10/10 "
            f"split by trajectory; got {n_groups}"
        )
    f_train, f_calib, f_eval = fractions
    if min(fractions) <= 0 or not math.isclose(f_train + f_calib + f_eval, 1.0):
        raise ValueError(f"split fractions must be positive and sum to 1; got {fractions}")
    n_eval_g = max(1, int(math.floor(f_eval * n_groups + 0.5)))
    n_calib_g = max(1, int(math.floor(f_calib * n_groups + 0.5)))
    n_train_g = n_groups - n_eval_g - n_calib_g
    if n_train_g < 1:
        raise ValueError(f"split fractions {fractions} leave no training trajectory out of {n_groups}")
    perm = np.random.default_rng(seed).permutation(n_groups)
    split_of_group = np.empty(n_groups, dtype=np.int64)
    split_of_group[perm[:n_train_g]] = 0
    split_of_group[perm[n_train_g : n_train_g + n_calib_g]] = 1
    split_of_group[perm[n_train_g + n_calib_g :]] = 2
    split = split_of_group[inverse.reshape(-1)]
    return tuple(np.flatnonzero(split == s) for s in range(3))  # type: ignore[return-value]


def _fit_logistic(x: np.ndarray, y: np.ndarray, l2: float, max_iter: int) -> tuple[np.ndarray, float]:
    """Fit ``p(y=1|x) = sigmoid(x @ w + b)`` by full-batch L-BFGS (torch, float64).

    Minimises the mean binary cross-entropy (nats) plus ``0.5 * l2 * ||w||^2`` (the bias is not
    penalised). The objective is strictly convex for ``l2 > 0``, so the optimum is unique and the
    deterministic optimiser started from ``w = 0``, ``b = logit(mean(y))`` always finds the same one.
    """
    xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))
    yt = torch.from_numpy(y.astype(np.float64))
    prior = float(yt.mean())
    w = torch.zeros(xt.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.tensor(math.log(prior / (1.0 - prior)), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS(
        [w, b],
        lr=1.0,
        max_iter=max_iter,
        max_eval=2 * max_iter,
        tolerance_grad=1e-10,
        tolerance_change=1e-14,
        history_size=50,
        line_search_fn="strong_wolfe",
    )

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt)
        loss = loss + 0.5 * l2 * torch.dot(w, w)
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach().numpy(), float(b.detach())


def _nll_nats(logits: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-sample ``-log p(y | logit)`` in nats, computed stably as ``softplus(z) - y z``."""
    return np.logaddexp(0.0, logits) - y * logits


def _fit_temperature(logits: np.ndarray, y: np.ndarray, bounds: tuple[float, float]) -> float:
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
        beta = math.exp(log_beta)
        prob = 0.5 * (1.0 + np.tanh(0.5 * beta * logits))  # = sigmoid(beta z), overflow-free
        return float(np.mean((prob - y) * logits))

    lo, hi = -math.log(t_max), -math.log(t_min)
    if slope(lo) >= 0.0:
        return t_max
    if slope(hi) <= 0.0:
        return t_min
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if slope(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    return math.exp(-0.5 * (lo + hi))


def observability_probe(
    embeddings: Any,
    labels: Any,
    groups: Any,
    seed: int = 0,
    *,
    l2: float = 1e-3,
    split: tuple[float, float, float] = (0.8, 0.1, 0.1),
    max_iter: int = 500,
    temperature_bounds: tuple[float, float] = (0.25, 1e2),
) -> ProbeResult:
    """Estimate how observable the safety label is from an embedding (Barber-Agakov MI bound).

    Procedure:

    1. Split the samples 80/10/10 BY GROUP (trajectory id) into train / calibration / evaluation,
       deterministically from ``seed`` (see :func:`_split_groups`), so no trajectory is shared.
    2. Standardise every feature with the training mean and standard deviation (constant features
       are only centred).
    3. Train a logistic-regression probe on the training split: mean BCE + ``0.5 * l2 * ||w||^2``,
       full-batch L-BFGS in float64 (deterministic, convex).
    4. Temperature scaling: fit one scalar ``T > 0`` on the calibration split by minimising the NLL
       of ``sigmoid(logit / T)``.
    5. On the evaluation split compute the cross-entropy of the scaled probe
       ``CE = -mean log2 q(y | x)`` and the label entropy ``H(Y)``. Since for any probe ``q``
       ``I(Y; X) = H(Y) - H(Y|X) >= H(Y) - CE`` (Barber & Agakov 2003), ``mi_bits = H(Y) - CE`` is a
       lower bound on the mutual information (up to estimation noise).

    ``H(Y)`` is the entropy of the label frequencies *on the evaluation split* so that ``H(Y)`` and
    ``CE`` are averages over the same samples; with this choice a probe that only outputs the base
    rate of the evaluation split gets exactly ``mi_bits = 0``.

    Args:
        embeddings: ``[N, D]`` features (numpy array or torch tensor); must be finite.
        labels: ``[N]`` safety labels in ``{0, 1}`` (1 = unsafe) or booleans.
        groups: ``[N]`` trajectory id of every sample (any sortable type).
        seed: seed of the group split.
        l2: L2 penalty on the probe weights (the objective's mean BCE is in nats).
        split: train / calibration / evaluation fractions of the groups.
        max_iter: maximum number of L-BFGS iterations.
        temperature_bounds: ``(T_min, T_max)`` searched by the temperature scaling. ``T_min = 0.25``
            (at most 4x sharper than the probe): a calibration split that the probe happens to
            separate would otherwise drive ``T`` towards 0 and the evaluation cross-entropy (and the
            MI bound) to large negative values on the first misclassified evaluation sample.

    Returns:
        A :class:`ProbeResult`.

    Raises:
        ValueError: mismatched lengths, non-finite embeddings, labels not in ``{0, 1}``, a single
            class in the data, fewer than 10 groups, or a split containing a single class.
    """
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

    parts = _split_groups(g, seed, split)
    for name, idx in zip(("evaluation", "calibration", "training"), parts[::-1]):
        if y[idx].min() == y[idx].max():
            n_groups = len(np.unique(g[idx]))
            raise ValueError(
                f"the {name} split ({n_groups} trajectories, {len(idx)} samples, seed={seed}) "
                f"contains only {'unsafe' if y[idx][0] else 'safe'} samples; H(Y) and the probe "
                "are undefined there. Use more trajectories containing both classes or another seed"
            )
    train, calib, evl = parts

    mean = x[train].mean(axis=0)
    std = x[train].std(axis=0)
    std[std == 0.0] = 1.0
    xs = (x - mean) / std

    w, b = _fit_logistic(xs[train], y[train], l2=l2, max_iter=max_iter)
    temperature = _fit_temperature(xs[calib] @ w + b, y[calib], temperature_bounds)

    logits = (xs[evl] @ w + b) / temperature
    y_eval = y[evl]
    ce_bits = float(np.mean(_nll_nats(logits, y_eval))) / _LN2
    h_bits = _binary_entropy_bits(float(y_eval.mean()))
    pred = logits > 0.0
    truth = y_eval == 1.0
    recall_unsafe = float(np.mean(pred[truth]))
    recall_safe = float(np.mean(~pred[~truth]))
    mi_bits = h_bits - ce_bits
    return ProbeResult(
        mi_normalized=mi_bits / h_bits,
        mi_bits=mi_bits,
        label_entropy_bits=h_bits,
        accuracy=float(np.mean(pred == truth)),
        balanced_accuracy=0.5 * (recall_unsafe + recall_safe),
        cross_entropy_bits=ce_bits,
        temperature=float(temperature),
        n_train=len(train),
        n_calib=len(calib),
        n_eval=len(evl),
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
