"""Tests of lerobot_safety.diagnostics: Wilson intervals, the safety confusion table, the
observability (mutual-information) probe and the plot helpers."""

from __future__ import annotations

import itertools
import math
from dataclasses import FrozenInstanceError

import numpy as np
import pytest
import torch

from lerobot_safety.diagnostics import (
    ProbeResult,
    SafetyConfusion,
    observability_probe,
    plot_failure_probability_histogram,
    plot_frame_strips,
    plot_intervention_histogram,
    plot_rate_bars,
    safety_confusion,
    wilson_interval,
)
from lerobot_safety.diagnostics import stats as stats_mod
from lerobot_safety.diagnostics.stats import L2_GRID
from lerobot_safety.diagnostics.synthetic import gaussian_normalized_mi, grouped_gaussian_data

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ==================================================================================================
# wilson_interval
# ==================================================================================================
# Newcombe, R. G. (1998), "Two-sided confidence intervals for the single proportion: comparison of
# seven methods", Stat. Med. 17:857-872, Table I; method 3 = Wilson score, method 4 = Wilson score
# with continuity correction. Each value was re-derived by hand from the closed forms (z = 1.959964,
# z^2 = 3.841459):
#   method 3: (2r + z^2 -/+ z sqrt(z^2 + 4 r (n - r) / n)) / (2 (n + z^2))
#   method 4: L = (2r + z^2 - 1 - z sqrt(z^2 - 2 - 1/n + 4 p (n q + 1))) / (2 (n + z^2))
#             U = (2r + z^2 + 1 + z sqrt(z^2 + 2 - 1/n + 4 p (n q - 1))) / (2 (n + z^2))
# Worked examples:
#   0/20, method 4, U: sqrt(3.841459 + 2 - 0.05 + 0) = sqrt(5.791459) = 2.406545;
#       (0 + 3.841459 + 1 + 1.959964 * 2.406545) / (2 * 23.841459) = 9.558289 / 47.682918 = 0.2005
#   0/20, method 3, U: (3.841459 + 1.959964 * sqrt(3.841459)) / 47.682918
#       = (3.841459 + 3.841459) / 47.682918 = 0.1611
#   1/29, method 4, L: 4 p (n q + 1) = 4 * (1/29) * 29 = 4; sqrt(3.841459 - 2 - 0.034483 + 4)
#       = sqrt(5.806976) = 2.409767; (2 + 3.841459 - 1 - 4.723057) / (2 * 32.841459)
#       = 0.118402 / 65.682918 = 0.0018
#   1/29, method 3, L: sqrt(3.841459 + 4 * 28 / 29) = sqrt(7.703528) = 2.775523;
#       (2 + 3.841459 - 5.439924) / 65.682918 = 0.401535 / 65.682918 = 0.0061
#   81/263, method 3, L: sqrt(3.841459 + 4 * 81 * 182 / 263) = sqrt(228.053) = 15.10142;
#       (162 + 3.841459 - 29.59824) / (2 * 266.841459) = 136.24322 / 533.68292 = 0.2553
NEWCOMBE_TABLE_I = [
    # (r, n, method 3 (no CC), method 4 (CC))
    (81, 263, (0.2553, 0.3662), (0.2535, 0.3682)),
    (15, 148, (0.0624, 0.1605), (0.0598, 0.1644)),
    (0, 20, (0.0, 0.1611), (0.0, 0.2005)),
    (1, 29, (0.0061, 0.1718), (0.0018, 0.1963)),
]


@pytest.mark.parametrize("r, n, plain, corrected", NEWCOMBE_TABLE_I)
def test_wilson_matches_newcombe_table(r, n, plain, corrected):
    assert wilson_interval(r, n, continuity_correction=False) == pytest.approx(plain, abs=6e-5)
    assert wilson_interval(r, n) == pytest.approx(corrected, abs=6e-5)
    assert wilson_interval(r, n, confidence=0.95, continuity_correction=True) == wilson_interval(r, n)


def test_wilson_matches_scipy_on_a_grid():
    stats = pytest.importorskip("scipy.stats")
    for n in (1, 2, 5, 17, 60, 250):
        for r in sorted({0, 1, n // 3, n // 2, n - 1, n}):
            for conf in (0.8, 0.95, 0.99):
                res = stats.binomtest(r, n).proportion_ci(confidence_level=conf, method="wilsoncc")
                assert wilson_interval(r, n, conf) == pytest.approx((res.low, res.high), abs=1e-9)
                res = stats.binomtest(r, n).proportion_ci(confidence_level=conf, method="wilson")
                got = wilson_interval(r, n, conf, continuity_correction=False)
                assert got == pytest.approx((res.low, res.high), abs=1e-9)


def test_wilson_boundary_conventions():
    assert wilson_interval(0, 7)[0] == 0.0
    assert wilson_interval(7, 7)[1] == 1.0
    # symmetry: the interval of n - r is the mirror image of the interval of r
    lo, hi = wilson_interval(3, 11)
    lo2, hi2 = wilson_interval(8, 11)
    assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2), abs=1e-12)


def test_wilson_properties():
    for n in (1, 3, 10, 41, 200):
        prev_low = prev_high = -1.0
        for r in range(n + 1):
            for cc in (False, True):
                lo, hi = wilson_interval(r, n, continuity_correction=cc)
                assert 0.0 <= lo <= r / n <= hi <= 1.0
            plain = wilson_interval(r, n, continuity_correction=False)
            corrected = wilson_interval(r, n)
            assert corrected[0] <= plain[0] + 1e-12 and plain[1] <= corrected[1] + 1e-12
            narrow, wide = wilson_interval(r, n, 0.8), wilson_interval(r, n, 0.99)
            assert wide[0] <= narrow[0] and narrow[1] <= wide[1]
            # both ends are non-decreasing in the number of successes
            assert corrected[0] >= prev_low and corrected[1] >= prev_high
            prev_low, prev_high = corrected
    # more data at the same proportion -> a narrower interval
    widths = [np.subtract(*wilson_interval(n // 4, n)[::-1]) for n in (8, 40, 200, 1000)]
    assert all(a > b for a, b in itertools.pairwise(widths))


def test_wilson_accepts_numpy_integers():
    assert wilson_interval(np.int64(3), np.int32(10)) == wilson_interval(3, 10)


@pytest.mark.parametrize(
    "args, match",
    [
        ((0, 0), "n must be positive"),
        ((1, -3), "n must be positive"),
        ((-1, 10), r"successes must lie in \[0, n\]"),
        ((11, 10), r"successes must lie in \[0, n\]"),
        ((2.5, 10), "successes must be an integer"),
        ((2, 10, 1.0), "confidence"),
        ((2, 10, 0.0), "confidence"),
    ],
)
def test_wilson_errors(args, match):
    with pytest.raises(ValueError, match=match):
        wilson_interval(*args)


# ==================================================================================================
# safety_confusion
# ==================================================================================================
def test_safety_confusion_hand_example():
    #   index          0  1  2  3  4  5  6  7  8  9
    pred_unsafe = [0, 0, 0, 0, 0, 1, 1, 1, 0, 1]
    true_unsafe = [0, 0, 0, 0, 1, 1, 0, 1, 1, 1]
    # TS (pred safe, safe)      : 0 1 2 3 -> 4
    # FS (pred safe, unsafe)    : 4 8     -> 2
    # FU (pred unsafe, safe)    : 6       -> 1
    # TU (pred unsafe, unsafe)  : 5 7 9   -> 3
    # F1 safe:   precision 4/6, recall 4/5 -> 2 (8/15) / (22/15) = 16/22 = 8/11 = 2*4 / (2*4 + 2 + 1)
    # F1 unsafe: precision 3/4, recall 3/5 -> 2 (9/20) / (27/20) = 18/27 = 2/3  = 2*3 / (2*3 + 1 + 2)
    res = safety_confusion(pred_unsafe, true_unsafe)
    assert isinstance(res, SafetyConfusion)
    assert (res.ts, res.fs, res.fu, res.tu) == pytest.approx((0.4, 0.2, 0.1, 0.3))
    assert res.n == 10
    assert res.f1 == pytest.approx(8 / 11)
    assert res.f1_unsafe == pytest.approx(2 / 3)
    assert res.to_dict() == {
        "ts": res.ts, "fs": res.fs, "fu": res.fu, "tu": res.tu, "n": 10,
        "f1": res.f1, "f1_unsafe": res.f1_unsafe,
    }
    with pytest.raises(FrozenInstanceError):
        res.ts = 0.0  # type: ignore[misc]
    # the same table from booleans, torch tensors and a [2, 5] layout
    as_bool = safety_confusion(np.array(pred_unsafe, bool), torch.tensor(true_unsafe, dtype=torch.bool))
    as_grid = safety_confusion(np.reshape(pred_unsafe, (2, 5)), np.reshape(true_unsafe, (2, 5)))
    assert as_bool == res and as_grid == res


def test_safety_confusion_undefined_and_zero_f1():
    # every sample unsafe and predicted unsafe: SAFE never occurs nor is predicted -> nan
    res = safety_confusion([1, 1, 1], [1, 1, 1])
    assert math.isnan(res.f1) and res.f1_unsafe == 1.0 and res.tu == 1.0
    res = safety_confusion([0, 0], [0, 0])
    assert res.f1 == 1.0 and math.isnan(res.f1_unsafe)
    # unsafe occurs but is never predicted: F1_unsafe is defined and equals 0
    res = safety_confusion([0, 0, 0, 0], [1, 0, 0, 0])
    assert res.f1_unsafe == 0.0 and res.fs == 0.25
    assert res.f1 == pytest.approx(2 * 3 / (2 * 3 + 1 + 0))


@pytest.mark.parametrize(
    "pred, true, match",
    [
        ([], [], "empty"),
        ([0, 1], [0, 1, 1], "same shape"),
        ([0, 2], [0, 1], "pred_unsafe must contain only 0"),
        ([0, 1], [0.5, 1], "true_unsafe must contain only 0"),
        ([0, 1], [float("nan"), 1], "true_unsafe"),
    ],
)
def test_safety_confusion_errors(pred, true, match):
    with pytest.raises(ValueError, match=match):
        safety_confusion(pred, true)


# ==================================================================================================
# observability_probe
# ==================================================================================================
def _grouped(n_groups: int, per_group: int) -> np.ndarray:
    return np.repeat(np.arange(n_groups), per_group)


def _penalised_logistic_gradient(x, y, theta, l2, weights=None):
    """Gradient of mean_i w_i (softplus(z_i) - y_i z_i) / mean(w) + l2/2 ||w||^2 (bias unpenalised), by hand."""
    w = np.ones(len(y)) if weights is None else weights / weights.mean()
    z = x @ theta[:-1] + theta[-1]
    r = w * (1.0 / (1.0 + np.exp(-z)) - y) / len(y)
    return np.concatenate([x.T @ r + l2 * theta[:-1], [r.sum()]])


@pytest.mark.parametrize("newton", [True, False])
@pytest.mark.parametrize("l2", [1.0, 1e-3])
def test_probe_fit_reaches_the_unique_optimum_of_the_penalised_likelihood(monkeypatch, newton, l2):
    """Both solvers of the probe (Newton up to _NEWTON_MAX_FEATURES features, L-BFGS above) end at a
    stationary point of the strictly convex objective, i.e. its unique minimiser, also on the badly
    conditioned near-separable data of a weak penalty; weights act like repeated rows."""
    rng = np.random.default_rng(3)
    n, d = 600, 24
    x = rng.normal(size=(n, d))
    y = (x[:, 0] + 0.3 * x[:, 1] + 0.15 * rng.normal(size=n) > 0.8).astype(float)  # near-separable
    monkeypatch.setattr(stats_mod, "_NEWTON_MAX_FEATURES", d if newton else d - 1)
    theta = stats_mod._fit_logistic(x, y, l2, max_iter=500)
    grad = _penalised_logistic_gradient(x, y, theta, l2)
    assert np.abs(grad).max() < (1e-6 if newton else 1e-4), np.abs(grad).max()
    # the other solver from another start lands on the same weights
    monkeypatch.setattr(stats_mod, "_NEWTON_MAX_FEATURES", d - 1 if newton else d)
    other = stats_mod._fit_logistic(x, y, l2, max_iter=2000, init=rng.normal(size=d + 1))
    assert np.abs(other - theta).max() < 1e-2 * max(1.0, np.abs(theta).max())
    # integer weights equal repeated rows
    mult = rng.integers(1, 4, size=n).astype(float)
    monkeypatch.setattr(stats_mod, "_NEWTON_MAX_FEATURES", d if newton else d - 1)
    weighted = stats_mod._fit_logistic(x, y, l2, max_iter=500, weights=mult)
    rep = np.repeat(np.arange(n), mult.astype(int))
    assert np.abs(_penalised_logistic_gradient(x[rep], y[rep], weighted, l2)).max() < (1e-6 if newton else 1e-4)
    if newton:  # the Hessian accumulated over row blocks (here 7 rows each) gives the same fit
        monkeypatch.setattr(stats_mod, "_HESSIAN_ROWS", 7)
        np.testing.assert_allclose(stats_mod._fit_logistic(x, y, l2, max_iter=500), theta, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("block", [7, 16384])
def test_newton_hessian_is_the_weighted_gram_matrix_of_the_features_and_bias(monkeypatch, block):
    """The Newton Hessian (symmetric rank-k updates over row blocks) against [x, 1]^T diag(s) [x, 1] summed
    row by row: symmetric, and equal in every entry."""
    rng = np.random.default_rng(11)
    n, d = 45, 6
    x = rng.normal(size=(n, d))
    s = rng.random(n)
    s[:5] = 0.0  # saturated probabilities contribute nothing
    monkeypatch.setattr(stats_mod, "_HESSIAN_ROWS", block)
    expected = np.zeros((d + 1, d + 1))
    for xi, si in zip(x, s, strict=True):
        row = np.append(xi, 1.0)
        expected += si * np.outer(row, row)
    hess = stats_mod._logistic_hessian(x, s)
    np.testing.assert_allclose(hess, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(hess, hess.T)


def _true_normalized_mi(prior: float, separation: float) -> float:
    """I(Y;X)/H(Y) for y ~ Bernoulli(prior), x | y ~ N(mu_y, I) with |mu_1 - mu_0| = separation.

    Only the projection u on (mu_1 - mu_0) / separation carries information: u | y=0 ~ N(0, 1),
    u | y=1 ~ N(separation, 1). I = H(Y) - E_u[H(Y | u)] with the posterior
    P(y=1 | u) = prior N(u - separation) / ((1 - prior) N(u) + prior N(u - separation)),
    integrated numerically with scipy.integrate.quad.
    """
    integrate = pytest.importorskip("scipy.integrate")
    norm = pytest.importorskip("scipy.stats").norm

    def h2(p: float) -> float:
        return -sum(q * math.log2(q) for q in (p, 1 - p) if q > 0)

    def integrand(u: float) -> float:
        safe, unsafe = (1 - prior) * norm.pdf(u), prior * norm.pdf(u - separation)
        return (safe + unsafe) * h2(unsafe / (safe + unsafe))

    cond_entropy, _ = integrate.quad(integrand, -12.0, separation + 12.0, limit=200)
    return (h2(prior) - cond_entropy) / h2(prior)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_probe_uninformative_features(seed):
    rng = np.random.default_rng(100 + seed)
    n_groups, per_group = 200, 20
    x = rng.normal(size=(n_groups * per_group, 16))
    y = rng.random(n_groups * per_group) < 0.4
    res = observability_probe(x, y, _grouped(n_groups, per_group), seed=seed, refits=4)
    assert 0.0 <= res.mi_normalized < 0.02  # never a large positive value, never negative
    raw = res.label_entropy_bits - res.cross_entropy_bits
    assert abs(raw / res.label_entropy_bits) < 0.05
    # clipped at the label-prior baseline 0 (a negative raw bound is reported, and flagged)
    assert res.mi_normalized_raw == pytest.approx(raw / res.label_entropy_bits)
    assert res.mi_bits == pytest.approx(max(0.0, raw))
    assert res.clipped == (raw < 0.0)
    assert res.mi_normalized == pytest.approx(res.mi_bits / res.label_entropy_bits)
    assert res.ci_low == 0.0 <= res.mi_normalized <= res.ci_high < 0.05  # the interval reaches 0
    assert abs(res.balanced_accuracy - 0.5) < 0.06


def test_probe_deterministic_label_is_fully_observable():
    rng = np.random.default_rng(7)
    n_groups, per_group = 100, 20
    n = n_groups * per_group
    y = rng.random(n) < 0.3
    x = rng.normal(size=(n, 6))
    x[:, 0] = np.where(y, 1.0, -1.0) * (2.0 + rng.exponential(size=n))  # margin of 4 around 0
    assert np.array_equal(x[:, 0] > 0, y)
    res = observability_probe(x, y.astype(np.int64), _grouped(n_groups, per_group), refits=4)
    assert res.mi_normalized > 0.9 and res.ci_high > 0.9
    # never above the label entropy, even where the bias correction overshoots (then flagged)
    assert res.mi_normalized <= 1.0 and res.mi_bits <= res.label_entropy_bits
    assert res.clipped == (res.mi_normalized_raw > 1.0)
    assert res.accuracy == 1.0 and res.balanced_accuracy == 1.0
    assert res.cross_entropy_bits < 0.1 * res.label_entropy_bits


@pytest.mark.parametrize("prior, separation", [(0.3, 1.5), (0.5, 1.0), (0.2, 2.5)])
def test_probe_matches_true_mutual_information_of_gaussians(prior, separation):
    rng = np.random.default_rng(11)
    n_groups, per_group, dim = 600, 40, 4
    n = n_groups * per_group
    y = rng.random(n) < prior
    mu1 = np.zeros(dim)
    mu1[:2] = separation / math.sqrt(2.0)  # |mu_1 - mu_0| = separation, spread over two features
    x = rng.normal(size=(n, dim)) + y[:, None] * mu1
    truth = _true_normalized_mi(prior, separation)
    # Cross-fitting pools all 24,000 samples (independent here), so the estimate must be close to the
    # truth and its interval must cover it.
    results = [observability_probe(x, y, _grouped(n_groups, per_group), seed=0, refits=4)]
    estimates = np.array([r.mi_normalized for r in results])
    assert np.all(np.abs(estimates - truth) < 0.03), (estimates, truth)
    assert all(r.ci_low <= truth <= r.ci_high and r.ci_high - r.ci_low < 0.08 for r in results), results
    # the probe is well specified (the Bayes posterior is logistic), so little rescaling is needed
    assert all(0.5 < r.temperature < 2.0 for r in results)


def test_synthetic_truth_matches_quadrature_and_the_bayes_probe():
    # the generator's truth against this file's own quadrature ...
    for prior, separation in [(0.3, 1.5), (0.5, 1.0), (0.2, 2.5)]:
        assert gaussian_normalized_mi(prior, separation) == pytest.approx(
            _true_normalized_mi(prior, separation), abs=1e-9)
    # ... and against the cross-entropy of the Bayes posterior on a large correlated sample: the
    # grouping (Markov labels, AR(1) noise, decaying spectrum) leaves each sample's joint law intact
    data = grouped_gaussian_data(0.6, n_groups=600, frames=100, dim=8, seed=3)
    y = data.labels.astype(np.float64)
    ce = np.mean(np.logaddexp(0.0, data.bayes_logits) - y * data.bayes_logits) / math.log(2.0)
    h = -(y.mean() * math.log2(y.mean()) + (1 - y.mean()) * math.log2(1 - y.mean()))
    assert data.true_normalized_mi == pytest.approx(0.6, abs=1e-9)
    assert 1.0 - ce / h == pytest.approx(0.6, abs=0.02)
    assert abs(y.mean() - 0.3) < 0.03
    # within a group, neighbouring labels and embeddings are strongly correlated
    lab = data.labels.reshape(600, 100)
    assert np.mean(lab[:, 1:] == lab[:, :-1]) > 0.95


@pytest.mark.parametrize("level", [0.1, 0.3, 0.6, 0.9])
def test_probe_interval_covers_known_mi_at_study_sizes(level):
    """A small version of ``benchmarks/bench_probe.py`` (50 repetitions, several dimensions): 110
    trajectories of 25 correlated frames (the studies probe every 2nd-4th frame of their held-out
    trajectories), 32-dimensional embeddings. Three data sets per level: at least two intervals cover the
    truth, median |error| <= 0.05."""
    errors, covered = [], []
    for rep in range(3):
        data = grouped_gaussian_data(level, frames=25, dim=32, seed=1000 * rep)
        res = observability_probe(data.embeddings, data.labels, data.groups, seed=rep)
        errors.append(res.mi_normalized - data.true_normalized_mi)
        covered.append(res.ci_low <= data.true_normalized_mi <= res.ci_high)
    assert max(abs(e) for e in errors) < 0.1, errors
    assert np.median(np.abs(errors)) <= 0.05
    assert sum(covered) >= 2, (errors, covered)


def test_probe_bootstrap_weights_equal_duplicated_trajectories():
    """A refit on a cluster-bootstrap resample (weights = group multiplicities, step 6) must equal the plain
    cross-fitting of the resample written out: every drawn trajectory repeated as often as it was drawn,
    the absent ones removed (same folds per trajectory, same penalty plan)."""
    rng = np.random.default_rng(21)
    n_groups, per_group = 30, 8
    groups = _grouped(n_groups, per_group)
    y = (rng.random(n_groups * per_group) < 0.4).astype(np.float64)
    x = rng.normal(size=(n_groups * per_group, 3)) + 1.5 * y[:, None]
    fold_of_group = np.arange(n_groups) % 5
    mult = np.bincount(rng.integers(0, n_groups, size=n_groups), minlength=n_groups).astype(np.float64)
    plan = (0, np.zeros(4))
    args = (5, (0.1,), 500, (0.25, 100.0), True, 0)
    weighted = stats_mod._cross_fit(x, y, groups, fold_of_group[groups], *args, weights=mult[groups], plan=plan)
    rows = np.concatenate([np.flatnonzero(groups == g) for g in range(n_groups) for _ in range(int(mult[g]))])
    copies = stats_mod._cross_fit(x[rows], y[rows], groups[rows], fold_of_group[groups[rows]], *args, plan=plan)
    assert weighted.temperatures == pytest.approx(copies.temperatures, rel=1e-4)
    w = mult[groups]
    assert np.sum(w * weighted.nll) == pytest.approx(np.sum(copies.nll), rel=1e-5)
    # and per sample: a copy of a drawn sample has the loss of its weighted original
    src = {int(r): i for i, r in enumerate(rows)}
    assert np.allclose(weighted.nll[list(src)], copies.nll[list(src.values())], rtol=1e-4, atol=1e-6)


def test_probe_interval_is_the_basic_bootstrap_interval_without_refits():
    """With ``refits=0`` the interval is ``[2 raw - q_hi, 2 raw - q_lo]`` of the fixed-probe cluster bootstrap
    (recomputed here from the same folds and draws): its long arm is opposite the bootstrap law's long tail."""
    rng = np.random.default_rng(8)
    n_groups, per_group = 60, 15
    groups = _grouped(n_groups, per_group)
    # a few trajectories with a rare, badly predicted unsafe stretch skew the per-trajectory losses
    y = np.zeros(n_groups * per_group, dtype=bool)
    y[rng.random(n_groups * per_group) < 0.25] = True
    x = rng.normal(size=(len(y), 4)) + 1.2 * y[:, None]
    res = observability_probe(x, y, groups, seed=3, refits=0, n_boot=4000)
    # the same folds and bootstrap draws as the probe (seeded generator, same order of use)
    gen = np.random.default_rng(3)
    yf = y.astype(np.float64)
    fold = stats_mod._assign_folds(yf, groups, n_groups, 5, gen)[groups]
    base = stats_mod._cross_fit(x, yf, groups, fold, 5, L2_GRID, 500, (0.25, 100.0), True, 3)
    draw = gen.integers(0, n_groups, size=(4000, n_groups))
    per_group_nll = np.bincount(groups, weights=base.nll / math.log(2.0))
    cnt, pos = np.full(n_groups, per_group)[draw].sum(1), np.bincount(groups, weights=yf)[draw].sum(1)
    p = pos / cnt
    stat = 1.0 - per_group_nll[draw].sum(1) / cnt / -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    q_lo, q_hi = np.quantile(stat, [0.025, 0.975])
    raw = res.mi_normalized_raw
    assert (res.ci_low, res.ci_high) == pytest.approx((2 * raw - q_hi, 2 * raw - q_lo), abs=1e-9)


def test_probe_result_fields_split_sizes_and_determinism():
    rng = np.random.default_rng(5)
    n_groups, per_group = 50, 12
    n = n_groups * per_group
    y = rng.random(n) < 0.5
    x = rng.normal(size=(n, 3)) + y[:, None]
    groups = _grouped(n_groups, per_group)
    res = observability_probe(x, y, groups, seed=4, refits=3)
    assert isinstance(res, ProbeResult)
    # 50 trajectories -> 5 folds of 10; each probe trains on 40 trajectories of 12 samples, and its
    # temperature and penalty are chosen on the same 480 samples scored out of fold; all 600 are scored
    assert (res.n_train, res.n_calib, res.n_eval) == (480, 480, 600)
    assert (res.n_groups, res.folds, res.n_boot, res.confidence) == (50, 5, 2000, 0.95)
    assert set(res.to_dict()) == {
        "mi_normalized", "mi_bits", "label_entropy_bits", "accuracy", "balanced_accuracy",
        "cross_entropy_bits", "temperature", "n_train", "n_calib", "n_eval", "ci_low", "ci_high",
        "mi_normalized_raw", "clipped", "n_groups", "folds", "l2", "confidence", "n_boot",
    }
    assert len(res.l2) == 5 and all(v in L2_GRID for v in res.l2)
    assert 0.0 < res.label_entropy_bits <= 1.0 and res.temperature > 0
    assert 0.0 <= res.ci_low <= res.mi_normalized <= res.ci_high <= 1.0
    with pytest.raises(FrozenInstanceError):
        res.mi_bits = 0.0  # type: ignore[misc]
    # same seed -> identical result, also from torch inputs and shuffled samples
    assert observability_probe(x, y, groups, seed=4, refits=3) == res
    as_torch = [torch.from_numpy(a) for a in (x, y, groups)]
    assert observability_probe(*as_torch, seed=4, refits=3) == res
    perm = rng.permutation(n)
    shuffled = observability_probe(x[perm], y[perm], groups[perm], seed=4, refits=3).to_dict()
    ref = res.to_dict()
    assert shuffled.pop("l2") == ref.pop("l2") and shuffled.pop("clipped") == ref.pop("clipped")
    assert shuffled == pytest.approx(ref, rel=1e-5, abs=1e-6)
    # another seed -> another assignment of the trajectories to folds
    assert observability_probe(x, y, groups, seed=5, refits=3) != res
    # string group ids work as well
    assert observability_probe(x, y, np.array([f"traj{g:03d}" for g in groups]), seed=4, refits=3) == res


def test_probe_error_single_class():
    x = np.random.default_rng(0).normal(size=(200, 3))
    with pytest.raises(ValueError, match="only one class"):
        observability_probe(x, np.zeros(200), _grouped(20, 10))


def test_probe_point_estimate_never_exceeds_the_label_entropy():
    # 12 short trajectories, classes separated by 6 sd: the bias correction of the nearly perfect probe can
    # push H(Y) - CE above H(Y); I(Y; X) <= H(Y) bounds the reported value (and the clip is flagged)
    rng = np.random.default_rng(1)
    y = rng.random(120) < 0.3
    x = rng.normal(size=(120, 2))
    x[:, 0] += 6.0 * y
    res = observability_probe(x, y, _grouped(12, 10), refits=3, n_boot=200)
    assert res.mi_normalized_raw > 1.0 and res.clipped
    assert res.mi_normalized == 1.0 and res.mi_bits == res.label_entropy_bits and res.ci_high <= 1.0


def test_probe_constant_label_trajectories_pool_over_folds():
    # Every trajectory has a constant label. The old single 10 % evaluation split held one trajectory
    # (one class: H(Y) undefined); the pooled cross-fitting scores all ten and finds no information.
    x = np.random.default_rng(0).normal(size=(100, 3))
    y = np.repeat(np.arange(10) % 2, 10)
    res = observability_probe(x, y, _grouped(10, 10), seed=0, refits=3)
    assert res.n_eval == 100 and res.label_entropy_bits == pytest.approx(1.0)
    assert res.mi_normalized < 0.1 and res.ci_low == 0.0


def test_probe_error_single_class_in_training_folds():
    # only trajectory 0 holds unsafe samples: the folds without it have no unsafe sample to train on
    x = np.random.default_rng(0).normal(size=(200, 3))
    y = np.zeros(200)
    y[:5] = 1
    with pytest.raises(ValueError, match="training folds of .* contain only safe samples"):
        observability_probe(x, y, _grouped(20, 10))


def test_probe_error_too_few_groups():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="at least 10 distinct groups.*got 9"):
        observability_probe(rng.normal(size=(90, 3)), rng.random(90) < 0.5, _grouped(9, 10))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_probe_error_non_finite_embeddings(bad):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 3))
    x[17, 1] = bad
    with pytest.raises(ValueError, match="NaN or inf"):
        observability_probe(x, rng.random(200) < 0.5, _grouped(20, 10))


def test_probe_error_mismatched_lengths():
    rng = np.random.default_rng(0)
    x, y, g = rng.normal(size=(200, 3)), rng.random(200) < 0.5, _grouped(20, 10)
    with pytest.raises(ValueError, match="matching lengths"):
        observability_probe(x, y[:-1], g)
    with pytest.raises(ValueError, match="matching lengths"):
        observability_probe(x, y, g[:-1])
    with pytest.raises(ValueError, match=r"shape \[N, D\]"):
        observability_probe(x[:, 0], y, g)


@pytest.mark.parametrize("bad_value", [2, -1, 0.5])
def test_probe_error_labels_not_binary(bad_value):
    rng = np.random.default_rng(0)
    y = (rng.random(200) < 0.5).astype(np.float64)
    y[3] = bad_value
    with pytest.raises(ValueError, match=r"labels must contain only 0 \(safe\) and 1 \(unsafe\)"):
        observability_probe(rng.normal(size=(200, 3)), y, _grouped(20, 10))


# ==================================================================================================
# plots (smoke tests: a PNG is written and returned, inputs are validated)
# ==================================================================================================
def _assert_png(path) -> None:
    with open(path, "rb") as fh:
        assert fh.read(8) == PNG_MAGIC


def test_plots_write_pngs(tmp_path):
    rng = np.random.default_rng(0)
    out = plot_intervention_histogram(
        {"RGB": rng.uniform(0.5, 0.9, 40), "RGB+IR": rng.uniform(0.6, 0.8, 30), "none": []},
        tmp_path / "sub" / "interventions.png",
        quantity="heat h",
        threshold=0.8,
    )
    assert out == tmp_path / "sub" / "interventions.png"
    _assert_png(out)
    _assert_png(plot_intervention_histogram({"RGB": []}, tmp_path / "empty.png"))
    probs = rng.random(60)
    _assert_png(plot_failure_probability_histogram(probs, tmp_path / "p.png", eps=0.3))
    _assert_png(
        plot_failure_probability_histogram(
            torch.from_numpy(probs), tmp_path / "p_split.png", eps=0.3, labels=probs > 0.5
        )
    )
    rates = {"RGB": (3, 10), "MM": (10, 10), "RGB-MM": (0, 10)}
    _assert_png(plot_rate_bars(rates, tmp_path / "r.png", "lift rate"))
    frames = rng.integers(0, 256, size=(4, 16, 16, 3), dtype=np.uint8)
    _assert_png(
        plot_frame_strips(
            frames, frames[::-1].copy(), [0, 0, 1, 1], [0, 1, 1, 0], tmp_path / "f.png", "rollout"
        )
    )
    _assert_png(plot_frame_strips(frames[:1], frames[:1], [1], [0], tmp_path / "f1.png", "one frame"))


def test_plot_input_errors(tmp_path):
    frames = np.zeros((3, 8, 8, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="same length"):
        plot_frame_strips(frames, frames[:2], [0, 0, 1], [0, 0, 1], tmp_path / "x.png", "t")
    with pytest.raises(ValueError, match="uint8"):
        plot_frame_strips(frames.astype(float), frames, [0, 0, 1], [0, 0, 1], tmp_path / "x.png", "t")
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\]"):
        plot_frame_strips(frames[..., 0], frames, [0, 0, 1], [0, 0, 1], tmp_path / "x.png", "t")
    with pytest.raises(ValueError, match="same length as probs"):
        plot_failure_probability_histogram([0.1, 0.2], tmp_path / "x.png", labels=[True])
    with pytest.raises(ValueError, match="successes"):
        plot_rate_bars({"bad": (5, 3)}, tmp_path / "x.png", "bad")
