"""Tests of the conformal calibration of the shield threshold (lerobot_safety.shields)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lerobot_safety.shields import (
    conformal_rank,
    conformal_report,
    conformal_threshold,
    minimum_calibration_samples,
)

# worst-case failure probabilities of 9 calibration chunks that led to a failure
PROBS_9 = [0.95, 0.40, 0.72, 0.10, 0.88, 0.55, 0.30, 0.65, 0.81]
# scores s = 1 - p           : 0.05 0.60 0.28 0.90 0.12 0.45 0.70 0.35 0.19
# sorted scores (rank 1..9)  : 0.05 0.12 0.19 0.28 0.35 0.45 0.60 0.70 0.90


def test_threshold_by_hand_n9_alpha02():
    # k = ceil((9 + 1) * (1 - 0.2)) = ceil(8.0) = 8 -> q = 8th smallest score = 0.70 -> eps = 0.30
    report = conformal_report(PROBS_9, 0.2)
    assert report["n"] == 9 and report["k"] == 8 and report["alpha"] == 0.2
    assert report["q"] == pytest.approx(0.70)
    assert report["eps"] == pytest.approx(0.30)
    assert report["min_n"] == 4
    eps = conformal_threshold(PROBS_9, 0.2)
    assert eps == report["eps"]
    # eps is exactly the calibration probability 0.30, so that chunk is rejected (strict p < eps)
    accepted = [p for p in PROBS_9 if p < eps]
    assert accepted == [0.10]


def test_threshold_by_hand_other_ranks():
    # alpha = 0.1: k = ceil(10 * 0.9) = 9 -> q = largest score 0.90 -> eps = 0.10 (accepts none)
    assert conformal_threshold(PROBS_9, 0.1) == pytest.approx(0.10)
    # alpha = 0.3: k = ceil(10 * 0.7) = 7 exactly (binary round-off of 1 - 0.3 must not give 8)
    # -> q = 7th smallest score 0.60 -> eps = 0.40
    report = conformal_report(PROBS_9, 0.3)
    assert report["k"] == 7
    assert report["eps"] == pytest.approx(0.40)
    # alpha = 0.5: k = ceil(5.0) = 5 -> q = 0.35 -> eps = 0.65
    assert conformal_threshold(PROBS_9, 0.5) == pytest.approx(0.65)
    # alpha = 0.75: k = ceil(2.5) = 3 -> q = 0.19 -> eps = 0.81
    assert conformal_threshold(PROBS_9, 0.75) == pytest.approx(0.81)


def test_threshold_paper_setting_n50_alpha012():
    # k = ceil(51 * 0.88) = ceil(44.88) = 45; with p_i = i / 100 for i = 1..50 the scores are
    # 0.50 .. 0.99 and the 45th smallest is 0.94 -> eps = 0.06
    probs = np.arange(1, 51) / 100.0
    report = conformal_report(np.random.default_rng(0).permutation(probs), 0.12)
    assert report["k"] == 45
    assert report["eps"] == pytest.approx(0.06)


def test_ranks_and_minimum_samples():
    assert conformal_rank(9, 0.2) == 8
    assert conformal_rank(50, 0.12) == 45
    assert conformal_rank(5, 0.1) == 6
    # smallest n with ceil((n+1)(1-alpha)) <= n, i.e. n >= ceil(1/alpha) - 1
    expected = {0.1: 9, 0.12: 8, 0.2: 4, 0.05: 19, 0.3: 3, 0.5: 1, 0.9: 1, 0.01: 99, 0.07: 14}
    for alpha, n_min in expected.items():
        assert minimum_calibration_samples(alpha) == n_min, alpha
        conformal_threshold(np.linspace(0.0, 1.0, n_min), alpha)  # enough samples
        if n_min > 1:
            with pytest.raises(ValueError, match="at least"):
                conformal_threshold(np.linspace(0.0, 1.0, n_min - 1), alpha)


def test_too_few_samples_message():
    # n = 5, alpha = 0.1: k = ceil(6 * 0.9) = ceil(5.4) = 6 > 5; the minimum is n = 9
    with pytest.raises(ValueError) as info:
        conformal_threshold([0.9, 0.8, 0.7, 0.6, 0.5], 0.1)
    msg = str(info.value)
    assert "at least 9" in msg and "n=5" in msg and "alpha=0.1" in msg


@pytest.mark.parametrize(
    "probs, alpha, match",
    [
        ([], 0.1, "empty"),
        ([0.5] * 20, 0.0, "alpha"),
        ([0.5] * 20, 1.0, "alpha"),
        ([0.5] * 20, -0.2, "alpha"),
        ([0.5] * 20, float("nan"), "alpha"),
        ([0.5] * 19 + [float("nan")], 0.1, "NaN"),
        ([0.5] * 19 + [1.2], 0.1, r"\[0, 1\]"),
        ([0.5] * 19 + [-0.01], 0.1, r"\[0, 1\]"),
    ],
)
def test_input_errors(probs, alpha, match):
    with pytest.raises(ValueError, match=match):
        conformal_threshold(probs, alpha)


def test_accepts_torch_and_ties():
    probs = torch.tensor(PROBS_9, dtype=torch.float32, requires_grad=True)
    assert conformal_threshold(probs, 0.2) == pytest.approx(0.30)
    # all calibration probabilities equal: eps equals that value and rejects an equal new chunk
    assert conformal_threshold([0.4] * 20, 0.1) == 0.4


def _false_acceptance_rate(sampler, n: int, alpha: float, draws: int, rng: np.random.Generator) -> float:
    """Fraction of draws in which a new failure-inducing chunk, exchangeable with the n
    calibration chunks, is accepted by the shield (p_new < eps)."""
    accepted = 0
    for _ in range(draws):
        probs = sampler(rng, n + 1)
        accepted += probs[-1] < conformal_threshold(probs[:-1], alpha)
    return accepted / draws


def test_monte_carlo_guarantee_continuous_scores():
    # Continuous exchangeable scores: P(accept) = 1 - k/(n+1), which lies in
    # [alpha - 1/(n+1), alpha]; here 1 - 45/51 = 0.1176 for n = 50, alpha = 0.12.
    n, alpha, draws = 50, 0.12, 2000
    rng = np.random.default_rng(1234)
    rate = _false_acceptance_rate(lambda r, m: r.beta(2.0, 5.0, size=m), n, alpha, draws, rng)
    se = math.sqrt(alpha * (1 - alpha) / draws)
    assert rate <= alpha + 3 * se
    assert rate >= alpha - 1 / (n + 1) - 3 * se


def test_monte_carlo_guarantee_with_ties():
    # Heavily tied (discrete) probabilities: ties make the strict acceptance rarer, never likelier.
    n, alpha, draws = 50, 0.12, 2000
    rng = np.random.default_rng(99)
    rate = _false_acceptance_rate(lambda r, m: r.integers(0, 6, size=m) / 5.0, n, alpha, draws, rng)
    assert rate <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / draws)
