"""Conformal calibration of an MPS shield in closed loop (``lerobot-safety calibrate``).

1. Run the nominal policy with the shield *disabled* (every finite chunk accepted) on ``episodes``
   calibration episodes and, for every episode that really failed, take the chunk that led to the failure
   (the last chunk accepted at or before the first unsafe step) and its score ``max_k p_fail``.
2. ``eps = conformal_threshold(scores, alpha)``: under exchangeability, a new failure-inducing chunk is
   accepted (``max_k p_fail < eps``) with probability at most ``alpha``.
3. On a separate set of ``heldout_episodes`` (disjoint seeds), measure the empirical false-acceptance rate
   (failure-inducing chunks that ``eps`` would have accepted) with its Wilson interval.
4. Write ``eps`` into the shield's ``config.json`` (atomically, only after everything succeeded, with the
   shield's record re-sealed: eps, alpha, n and the checksum over config and parts) and a report
   (JSON + Markdown + the score histogram) into ``out``.

A threshold outside ``(0, 1)`` is an error and nothing is written: ``eps >= 1`` would accept every chunk
(the shield switched off), ``eps <= 0`` none.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_safety.diagnostics import plots, wilson_interval
from lerobot_safety.evaluation.rollout import EpisodeRecord, closed_loop_episodes
from lerobot_safety.shields.conformal import conformal_report, minimum_calibration_samples

HELDOUT_SEED_OFFSET = 1_000_000  # held-out seeds never overlap calibration seeds


def failure_inducing_score(record: EpisodeRecord) -> float | None:
    """``max_p_fail`` of the last chunk accepted at or before the first unsafe step (None if no failure)."""
    t_fail = record.first_violation
    if t_fail is None:
        return None
    for d in reversed(record.decisions[: t_fail + 1]):
        if d.get("replanned") and not d.get("intervened") and math.isfinite(d.get("max_p_fail", math.nan)):
            return float(d["max_p_fail"])
    return None


@dataclass
class CalibrationResult:
    n: int
    alpha: float
    eps: float
    k: int
    q: float
    calibration_episodes: int
    calibration_failures: int
    heldout_episodes: int
    heldout_failures: int
    heldout_false_accepts: int
    false_acceptance_rate: float | None  # None without held-out failures
    false_acceptance_ci: tuple[float, float] | None
    scores: list[float]
    heldout_scores: list[float]

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    def markdown(self) -> str:
        rate = (f"{self.false_acceptance_rate:.3f} ({self.false_acceptance_ci[0]:.3f}, {self.false_acceptance_ci[1]:.3f})"
                if self.false_acceptance_ci else "n/a (no held-out failures)")
        return "\n".join([
            "# Conformal calibration of the MPS shield",
            "",
            "| quantity | value |",
            "|---|---|",
            f"| alpha | {self.alpha} |",
            f"| calibration episodes / failures (n) | {self.calibration_episodes} / {self.n} |",
            f"| rank k = ceil((n+1)(1-alpha)) | {self.k} |",
            f"| q (k-th smallest score s = 1 - max p_fail) | {self.q:.4f} |",
            f"| **eps = 1 - q** | **{self.eps:.4f}** |",
            f"| held-out episodes / failures | {self.heldout_episodes} / {self.heldout_failures} |",
            f"| held-out false acceptances | {self.heldout_false_accepts} |",
            f"| false-acceptance rate (95% Wilson CI) | {rate} |",
            "",
            "![scores](calibration_scores.png)",
        ])


def _scores(records: list[EpisodeRecord]) -> list[float]:
    return [s for s in (failure_inducing_score(r) for r in records) if s is not None]


def check_threshold(eps: float, n: int, k: int) -> None:
    """Raise unless the calibrated ``eps`` gives a shield that can both accept and reject chunks."""
    if eps >= 1.0:
        raise ValueError(
            f"calibration gives eps = {eps}: the world model predicts max p_fail = 1.0 (saturated) for the k={k}-th "
            f"most confident of the n={n} failure-inducing chunks, so it cannot separate the calibration failures "
            "from other chunks; a shield with eps >= 1 would accept every chunk. Nothing was written: train the "
            "world model longer or calibrate with another nominal / more episodes"
        )
    if eps <= 0.0:
        raise ValueError(
            f"calibration gives eps = {eps}: the world model predicts p_fail = 0 for the k={k}-th of the n={n} "
            "failure-inducing chunks, so it does not see the calibration failures; a shield with eps <= 0 would "
            "accept no chunk. Nothing was written"
        )


def calibrate_shield(
    shield_path: str | Path,
    env_cfg,
    alpha: float,
    episodes: int,
    heldout_episodes: int,
    out: str | Path,
    seed: int = 0,
    batch_size: int = 1,
    device: str = "cpu",
    progress: bool = True,
) -> CalibrationResult:
    from lerobot_safety.policies.safety_shield.modeling_safety_shield import (
        SafetyShieldPolicy,
        write_sealed_config,
    )

    shield_path = Path(shield_path)
    config_file = shield_path / "config.json"
    saved = json.loads(config_file.read_text())
    if saved.get("type") != "safety_shield" or saved.get("mode") != "mps":
        raise ValueError(f"{shield_path} is not an MPS safety_shield folder (type={saved.get('type')}, mode={saved.get('mode')})")
    if episodes < minimum_calibration_samples(alpha):
        raise ValueError(
            f"alpha={alpha} needs at least {minimum_calibration_samples(alpha)} failing calibration episodes; "
            f"--episodes {episodes} cannot provide them"
        )
    shield = SafetyShieldPolicy.from_pretrained(shield_path)
    shield.config.device = device
    shield.config.enabled = False  # calibration runs the nominal unchecked, recording its scores
    calib = closed_loop_episodes(shield, env_cfg, episodes, batch_size, start_seed=seed, progress=progress)
    scores = _scores(calib)
    try:
        report = conformal_report(np.asarray(scores), alpha)
    except ValueError as err:
        raise ValueError(
            f"only {len(scores)} of {episodes} calibration episodes failed under the nominal policy: {err}. "
            "Run more --episodes (nothing was written)."
        ) from err
    eps = float(report["eps"])
    check_threshold(eps, int(report["n"]), int(report["k"]))
    held = closed_loop_episodes(shield, env_cfg, heldout_episodes, batch_size,
                                start_seed=seed + HELDOUT_SEED_OFFSET, progress=progress) if heldout_episodes else []
    held_scores = _scores(held)
    false_accepts = int(sum(s < eps for s in held_scores))
    rate = false_accepts / len(held_scores) if held_scores else None
    ci = tuple(wilson_interval(false_accepts, len(held_scores))) if held_scores else None
    result = CalibrationResult(
        n=len(scores), alpha=alpha, eps=eps, k=int(report["k"]), q=float(report["q"]),
        calibration_episodes=episodes, calibration_failures=len(scores), heldout_episodes=heldout_episodes,
        heldout_failures=len(held_scores), heldout_false_accepts=false_accepts, false_acceptance_rate=rate,
        false_acceptance_ci=ci, scores=scores, heldout_scores=held_scores,
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plots.plot_failure_probability_histogram(
        np.asarray(scores + held_scores),
        out / "calibration_scores.png",
        eps=eps,
        labels=np.asarray([False] * len(scores) + [True] * len(held_scores)),
        label_names=("calibration", "held-out"),
    )
    (out / "calibration_report.json").write_text(json.dumps(result.to_dict(), indent=2))
    (out / "calibration_report.md").write_text(result.markdown())
    saved.update(eps=eps, enabled=True, calibration={k: v for k, v in result.to_dict().items()
                                                     if k not in ("scores", "heldout_scores")})
    write_sealed_config(shield_path, saved)
    return result
