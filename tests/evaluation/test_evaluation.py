"""Closed-loop trials are reproducible: the same episode seeds give the same episodes, for a stochastic policy
too, whatever the process did before (the study's MPS stage runs after other stages in one process)."""

from __future__ import annotations

import itertools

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
