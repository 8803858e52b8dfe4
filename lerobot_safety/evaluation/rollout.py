"""Closed-loop trials on LeRobot's own evaluation rollout, with the privileged safety record of each episode.

:func:`closed_loop_episodes` runs a pretrained policy (a shield, a filter, a nominal) in one of our envs
through ``lerobot.scripts.lerobot_eval.rollout`` (the loop ``lerobot-eval`` uses, with the same policy and
env processors), and records per step what LeRobot's rollout does not keep: the env's privileged
``safety_status()`` (its safety quantity, unsafe, violated, env-specific flags) and, for shields, the policy's decision
(``last_decision``: intervened, reason, ``max_p_fail`` / ``Q``). The env must provide
``rollout_history()`` (see :mod:`lerobot_safety.envs.base`).

Reproducible: each batch of episodes runs inside LeRobot's ``seeded_context(first seed of the batch)``, so a
stochastic policy (the diffusion nominal's sampling noise) draws the same numbers whatever ran before in the
process, and the caller's random state is restored afterwards.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env, make_env_pre_post_processors
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.random_utils import seeded_context
from tqdm.auto import tqdm


@dataclass
class EpisodeRecord:
    """One closed-loop episode: privileged status per step (after each action) and shield decisions."""

    seed: int
    length: int
    status: list[dict[str, Any]]  # status[0] after reset, status[t + 1] after action t
    decisions: list[dict[str, Any]] = field(default_factory=list)  # decisions[t] for action t
    stop_reason: str | None = None  # the stop rules that ended the trial early (see stopped), None: ran its length

    @property
    def violated(self) -> bool:
        return any(s["unsafe"] for s in self.status[: self.length + 1])

    @property
    def first_violation(self) -> int | None:
        """Index ``t`` of the first action after which the state was unsafe (``None`` if never)."""
        for t, s in enumerate(self.status[1 : self.length + 1]):
            if s["unsafe"]:
                return t
        return None

    def any_status(self, key: str) -> bool:
        """Whether the status reported ``key`` True at some step of the episode (e.g. ``"escaped"``)."""
        return any(bool(s.get(key, False)) for s in self.status[: self.length + 1])

    def quantity(self, key: str) -> np.ndarray:
        """The privileged quantity ``key`` (e.g. the env's ``safety.quantity``) per status record."""
        return np.asarray([s[key] for s in self.status[: self.length + 1]], dtype=np.float64)

    @property
    def first_intervention(self) -> int | None:
        for t, d in enumerate(self.decisions[: self.length]):
            if d.get("intervened"):
                return t
        return None

    def stopped(self, status_keys: Sequence[str] = (), decision_below: Mapping[str, float] | None = None
                ) -> EpisodeRecord:
        """The episode as if it had stopped right after the first action ``t`` that meets a stop rule:

        * a status key of ``status_keys`` is True after it (``status[t + 1][key]``, e.g. ``"lifted"``);
        * a decision value ``decisions[t][key]`` of ``decision_below`` is a finite number below its threshold
          (e.g. ``{"margin": 0.0}``: the learned failure margin of the latent the policy decided on fell below
          zero; the action it decided is still executed and counted). A missing or non-finite value never stops.

        The stopped record carries ``stop_reason``: the rules that fired at ``t`` (``"lifted"``,
        ``"margin < 0"``, status keys first; ``", "``-joined if several), else it is returned unchanged.
        Stopped by a status key, the trial ended there: its last status says ``is_success`` iff no status up to
        it was unsafe; stopped by a decision rule alone, it ended before the task's end: ``is_success`` False.
        """
        below = dict(decision_below or {})
        for t in range(self.length):
            s = self.status[t + 1]
            fired = [k for k in status_keys if s.get(k, False)]
            by_status = bool(fired)
            d = self.decisions[t] if t < len(self.decisions) else {}
            for key, threshold in below.items():
                v = d.get(key)
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v < threshold:
                    fired.append(f"{key} < {threshold:g}")
            if fired:
                success = by_status and not any(x["unsafe"] for x in self.status[: t + 2])
                status = [*self.status[: t + 1], {**s, "is_success": success}]
                return replace(self, length=t + 1, status=status, stop_reason=", ".join(fired))
        return self


def _per_env(decision: dict[str, Any] | None, i: int) -> dict[str, Any]:
    if not decision:
        return {}
    return {k: (v[i] if isinstance(v, list) else v) for k, v in decision.items()}


def closed_loop_episodes(
    policy: PreTrainedPolicy,
    env_cfg: EnvConfig,
    n_episodes: int,
    batch_size: int = 1,
    start_seed: int = 0,
    progress: bool = True,
) -> list[EpisodeRecord]:
    """Run ``n_episodes`` (seeds ``start_seed, start_seed + 1, ...``) with LeRobot's rollout."""
    from lerobot.scripts.lerobot_eval import rollout

    if n_episodes < 1 or batch_size < 1:
        raise ValueError("n_episodes and batch_size must be >= 1")
    device = str(policy.config.device or "cpu")
    pre, post = make_pre_post_processors(
        policy_cfg=policy.config, pretrained_path=policy.config.pretrained_path,
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    records: list[EpisodeRecord] = []
    bar = tqdm(total=n_episodes, desc=f"closed loop {env_cfg.type}", unit="ep", disable=not progress)
    policy.eval()
    while len(records) < n_episodes:
        n = min(batch_size, n_episodes - len(records))
        envs = make_env(env_cfg, n_envs=n, use_async_envs=False)[env_cfg.type][0]
        decisions: list[dict | None] = []
        seeds = list(range(start_seed + len(records), start_seed + len(records) + n))
        try:
            with torch.no_grad(), seeded_context(seeds[0]):
                data = rollout(
                    envs, policy, env_pre, env_post, pre, post, seeds=seeds,
                    predicted_latents_callback=lambda p: decisions.append(getattr(p, "last_decision", None)),
                )
            histories = list(envs.call("rollout_history"))
        finally:
            envs.close()
        done = data["done"].numpy()
        for i, seed in enumerate(seeds):
            length = int(np.argmax(done[i])) + 1 if done[i].any() else done.shape[1]
            records.append(EpisodeRecord(
                seed=seed, length=length, status=histories[i][: length + 1],
                decisions=[_per_env(d, i) for d in decisions],
            ))
        bar.update(n)
    bar.close()
    return records
