"""Closed-loop trials are reproducible: the same episode seeds give the same episodes, for a stochastic policy
too, whatever the process did before (the study's MPS stage runs after other stages in one process)."""

from __future__ import annotations

import itertools

from lerobot_safety.evaluation.rollout import EpisodeRecord

import numpy as np
import torch
from factories import save_with_processors, tiny_diffusion_config

IMG = 16


def test_closed_loop_episodes_depend_only_on_their_seeds(tiny_unicycle_dataset, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_safety.envs.thermal_unicycle import ThermalUnicycleEnv
    from lerobot_safety.evaluation import closed_loop_episodes
    from lerobot_safety.shields.nominal import load_policy_strict

    torch.manual_seed(0)
    folder = save_with_processors(tiny_diffusion_config(IMG), tiny_unicycle_dataset, tmp_path / "diffusion")
    policy, _, _ = load_policy_strict(folder)
    env_cfg = ThermalUnicycleEnv(image_size=IMG, episode_length=12)

    # precondition: the diffusion nominal is stochastic (its sampling noise comes from torch's global RNG)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(folder))
    rng = np.random.default_rng(0)
    obs = pre({"observation.images.rgb": torch.from_numpy(rng.random((1, 3, IMG, IMG), dtype=np.float32)),
               "observation.state": torch.zeros(1, 4)})
    draws = []
    for seed in (1, 2):
        policy.reset()
        torch.manual_seed(seed)
        with torch.no_grad():
            draws.append(policy.select_action(dict(obs)))
    assert not torch.allclose(draws[0], draws[1])

    def run(prior_seed: int):
        torch.manual_seed(prior_seed)  # a different global random state before each call
        records = closed_loop_episodes(policy, env_cfg, 3, batch_size=2, start_seed=5, progress=False)
        after = torch.rand(1)
        torch.manual_seed(prior_seed)
        assert torch.equal(after, torch.rand(1)), "the caller's random state must be restored"
        return [[(s["px"], s["py"], s["heat"]) for s in r.status] for r in records]

    first, second = run(11), run(12)
    assert [len(ep) for ep in first] == [13, 13, 13]
    assert first == second
    # and the vehicle did move, so equal paths are not trivially equal
    assert any(abs(a[0] - b[0]) > 1e-6 for ep in first for a, b in itertools.pairwise(ep))


def _record(seed, lifted_after, margins, unsafe_after=None, length=6):
    """status[t + 1] after action t: lifted from action ``lifted_after`` on, unsafe from ``unsafe_after`` on;
    decisions[t] carry the margin ``margins[t]``."""
    status = [{"lifted": False, "unsafe": False, "ir_mean": 0.5}]
    for t in range(length):
        status.append({"lifted": lifted_after is not None and t >= lifted_after,
                       "unsafe": unsafe_after is not None and t >= unsafe_after, "ir_mean": 0.5 + 0.01 * t})
    last = status[-1]  # the env says is_success on its final step only: lifted then and never unsafe
    last["is_success"] = last["lifted"] and not any(x["unsafe"] for x in status)
    decisions = [{"intervened": m < 0.5, "margin": m} for m in margins]
    return EpisodeRecord(seed=seed, length=length, status=status, decisions=decisions)


def test_a_trial_stops_at_the_first_lift_or_the_first_negative_margin():
    rules = {"status_keys": ("lifted",), "decision_below": {"margin": 0.0}}
    # margin below zero at action 2, lift only after action 4: stopped after action 2, not a success
    rec = _record(0, lifted_after=4, margins=[1.0, 0.4, -0.1, -0.5, 0.2, 0.3]).stopped(**rules)
    assert rec.length == 3 and rec.stop_reason == "margin < 0" and not rec.status[-1]["is_success"]
    assert not rec.any_status("lifted") and rec.first_intervention == 1
    # lifted after action 1 while the margin is still positive: the lift ends it, a success (never unsafe)
    rec = _record(1, lifted_after=1, margins=[1.0, 0.4, -0.1, -0.5, 0.2, 0.3]).stopped(**rules)
    assert rec.length == 2 and rec.stop_reason == "lifted" and rec.status[-1]["is_success"]
    # both at the same action: both named, the status key first; the lift after an overheat is no success
    rec = _record(2, lifted_after=2, margins=[1.0, 0.4, -0.1, 0.1, 0.2, 0.3], unsafe_after=1).stopped(**rules)
    assert rec.length == 3 and rec.stop_reason == "lifted, margin < 0" and not rec.status[-1]["is_success"]
    # NaN (a fault: no latent) and missing margins never stop; zero is not below zero
    never = _record(3, lifted_after=None, margins=[float("nan"), 0.0, 0.2, 0.1, 0.3, 0.4])
    never.decisions[4] = {"intervened": True}
    assert never.stopped(**rules) is never and never.stop_reason is None
    # the threshold is the caller's: below 0.25 stops after action 1 (0.0 < 0.25), below -1 never
    assert never.stopped(decision_below={"margin": 0.25}).length == 2
    assert never.stopped(decision_below={"margin": 0.25}).stop_reason == "margin < 0.25"
    assert never.stopped(decision_below={"margin": -1.0}) is never


def test_report_counts_what_ended_each_trial():
    from lerobot_safety.evaluation.report import format_report_markdown, summarize_records
    from lerobot_safety.registry import get_env

    spec = get_env("wax_melting")
    rules = {"status_keys": ("lifted",), "decision_below": {"margin": 0.0}}
    records = [_record(0, 4, [1.0, 0.4, -0.1, -0.5, 0.2, 0.3]).stopped(**rules),
               _record(1, 1, [1.0, 0.4, -0.1, -0.5, 0.2, 0.3]).stopped(**rules),
               _record(2, None, [1.0] * 6).stopped(**rules)]
    summary = summarize_records(records, spec)
    assert summary["stops"] == {"margin < 0": 1, "lifted": 1, "ran its length": 1}
    assert [e["stop_reason"] for e in summary["episode_records"]] == ["margin < 0", "lifted", None]
    assert [e["length"] for e in summary["episode_records"]] == [3, 2, 6]
    assert summary["rates"]["lift"]["successes"] == 1 and summary["rates"]["success"]["successes"] == 1
    report = {**summary, "name": "x", "env_type": "wax_melting", "stop_on": "lifted", "stop_below": {"margin": 0.0}}
    md = format_report_markdown(report)
    assert "sets `lifted` or was decided with `margin` < 0" in md and "stopped by" in md
    assert "| margin < 0 |" in md and "| lifted |" in md
    # without stop rules the table has no such column (reports of other studies are unchanged)
    plain = summarize_records([_record(2, None, [1.0] * 6)], spec)
    assert "stopped by" not in format_report_markdown({**plain, "name": "x", "env_type": "wax_melting"})
