"""The MPS shield on the world model's clock (``frame_skip``), and the ViT shield on Rice Pouring in ``lerobot-eval``.

A world model with ``frame_skip = k`` takes one step per ``k`` env steps under the first env action of those
``k`` (:mod:`lerobot_safety.world_models.base`); the shield must filter every ``k``-th env step with that
action and imagine the chunk's actions at world-model steps only.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import cli, cli_env
from factories import save_with_processors
from lerobot.envs.utils import preprocess_observation

import lerobot_safety.policies  # noqa: F401  (registers our policy types)
from lerobot_safety.envs.rice_pouring import RicePouringEnv, RicePouringGymEnv
from lerobot_safety.policies.rice_demonstrator.configuration_rice_demonstrator import RiceDemonstratorConfig
from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy
from lerobot_safety.world_models.base import is_wm_step, subsample_actions, wm_steps

IMG, K = 16, 2


def test_env_step_to_world_model_step_helpers_by_hand():
    a = torch.arange(7.0).reshape(7, 1)  # env actions at env steps p, p+1, ... after a world-model step
    assert subsample_actions(a, 3)[:, 0].tolist() == [0, 3, 6]  # world-model steps at 0, 3, 6
    assert subsample_actions(a, 3, phase=1)[:, 0].tolist() == [2, 5]  # a[0] is 1 step after: next at 3 - 1
    assert subsample_actions(a, 3, phase=2)[:, 0].tolist() == [1, 4]
    assert subsample_actions(a, 3, horizon=2)[:, 0].tolist() == [0, 3]
    assert subsample_actions(a, 1)[:, 0].tolist() == list(range(7))  # frame_skip 1: every action
    for k in (1, 2, 3, 5):
        for p in range(k):
            for n in range(9):
                assert wm_steps(n, k, p) == len(subsample_actions(torch.zeros(n, 1), k, phase=p))
    assert wm_steps(16, 2) == 8 and wm_steps(1, 2, phase=1) == 0
    assert [is_wm_step(t, 2) for t in range(5)] == [True, False, True, False, True]
    with pytest.raises(ValueError, match="phase"):
        subsample_actions(a, 2, phase=2)
    with pytest.raises(ValueError, match="frame_skip"):
        subsample_actions(a, 0)


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def rice_dataset(tmp_path_factory) -> Path:
    """3 scripted-pour episodes of 30 frames at 16 px (the shield's nominal is that same pour, so its actions
    and states lie inside the world model's training envelope); fills drawn 50/50."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("vit_shield_data") / "rice_pour_tiny"
    return record_dataset(env="rice_pouring", episodes=3, root=root, seed=10, image_size=IMG, max_steps=30,
                          policy="pour", progress=False)


def vit_config(**overrides):
    from lerobot_safety.policies.safety_vit_wm.configuration_safety_vit_wm import SafetyViTWMConfig

    base = {"device": "cpu", "push_to_hub": False, "image_size": IMG, "frame_skip": K, "failure_window": 6,
            "val_fraction": 0.0, "conv_patch": 8, "conv_dim": 8, "conv_hidden": 4, "tactile_embed_dim": 8,
            "predictor_dim": 16, "depth": 1, "heads": 2, "mlp_dim": 32, "classifier_hidden": 16,
            "rgb_encoder": "conv", "tactile_encoder": "conv"}
    return SafetyViTWMConfig(**{**base, **overrides})


@pytest.fixture(scope="module")
def built_parts(rice_dataset, tmp_path_factory) -> dict[str, Path]:
    """An untrained ViT world model (frame_skip 2) built and saved on the dataset, its head marked trained (these
    tests check the shield's clock and fail-closed paths, not the predictions), and the pour nominal."""
    from lerobot_safety.policies.safety_vit_wm.modeling_safety_vit_wm import SafetyViTWMPolicy

    root = tmp_path_factory.mktemp("vit_shield_parts")
    torch.manual_seed(0)
    enc = save_with_processors(vit_config(phase="encoder"), rice_dataset, root / "enc")
    wm = save_with_processors(vit_config(phase="world_model", init_from=str(enc)), rice_dataset, root / "wm")
    policy = SafetyViTWMPolicy.from_pretrained(wm)
    policy.model.failure_head_steps.fill_(1)
    policy.save_pretrained(wm)
    nominal = save_with_processors(RiceDemonstratorConfig(mode="pour", device="cpu"), rice_dataset, root / "pour")
    return {"world_model": wm, "nominal": nominal}


def shield_of(parts, **kw) -> SafetyShieldPolicy:
    return SafetyShieldPolicy(SafetyShieldConfig(nominal_path=str(parts["nominal"]),
                                                 world_model_path=str(parts["world_model"]), device="cpu", **kw))


def to_batch(obs) -> dict:
    return preprocess_observation({"pixels": {k: v[None] for k, v in obs["pixels"].items()},
                                   "agent_pos": obs["agent_pos"][None]})


# ------------------------------------------------------------------------------------------------ the clock
def test_action_stride_defaults_to_the_world_models_frame_skip_and_a_contradiction_is_an_error(built_parts):
    shield = shield_of(built_parts)
    assert shield.wm.model.frame_skip == K and shield.config.action_stride == K == shield.frame_skip
    assert shield_of(built_parts, action_stride=K).frame_skip == K
    with pytest.raises(ValueError, match="action_stride=1 contradicts the world model's frame_skip=2"):
        shield_of(built_parts, action_stride=1)


def test_shield_filters_every_kth_step_with_its_first_action_and_imagines_on_the_clock(built_parts, monkeypatch):
    shield = shield_of(built_parts, enabled=False, n_execute=3)  # accepts every finite chunk: 3 actions each
    model = shield.wm.model
    lo, hi = (torch.as_tensor(shield._wm_normalizer.stats["action"][s], dtype=torch.float32) for s in ("min", "max"))
    chunk_env = lo + (hi - lo) * torch.linspace(0.1, 0.9, 6)[:, None]  # 6 distinct actions inside the data range
    monkeypatch.setattr(shield.chunker, "chunk", lambda batch: chunk_env[None])  # (the pour acts in env units)
    filtered, imagined = [], []
    orig_filter, orig_imagine = model.filter_step, model.imagine
    monkeypatch.setattr(model, "filter_step", lambda z, o, a: filtered.append((z is None, a)) or orig_filter(z, o, a))
    monkeypatch.setattr(model, "imagine", lambda z, a, sample=False: imagined.append(a) or orig_imagine(z, a, sample))
    env = RicePouringGymEnv(image_size=IMG)
    obs, _ = env.reset(seed=0)
    shield.reset()
    executed = []
    for _ in range(7):
        action = shield.select_action(to_batch(obs))
        executed.append(action[0])
        obs, *_ = env.step(action[0].numpy())
    wm = shield._to_wm
    torch.testing.assert_close(torch.stack(executed), chunk_env[[0, 1, 2, 0, 1, 2, 0]])  # replans at 0, 3, 6
    # filtered at env steps 0, 2, 4, 6 (episode start, then every k-th) with the action executed at 0, 2, 4
    assert [d["wm_step"] for d in shield.decision_log] == [True, False, True, False, True, False, True]
    assert [f[0] for f in filtered] == [True, False, False, False] and filtered[0][1] is None
    for (_, prev), t in zip(filtered[1:], (0, 2, 4), strict=True):
        torch.testing.assert_close(prev, wm(executed[t][None]))
    # step 0 (a world-model step): chunk[::2]; step 3 (1 env step after one): a_2, then chunk[1], chunk[3],
    # chunk[5] (env steps 4, 6, 8: the world-model steps); step 6: chunk[::2] again
    assert len(imagined) == 3
    torch.testing.assert_close(imagined[0][0], wm(chunk_env[[0, 2, 4]]))
    torch.testing.assert_close(imagined[1][0], wm(torch.stack([executed[2], *chunk_env[[1, 3, 5]]])))
    torch.testing.assert_close(imagined[2][0], wm(chunk_env[[0, 2, 4]]))


def check_fails_closed_on_nan_tactile(shield: SafetyShieldPolicy) -> None:
    env = RicePouringGymEnv(image_size=IMG)
    obs, _ = env.reset(seed=1)
    shield.reset()
    shield.select_action(to_batch(obs))
    obs, *_ = env.step(np.zeros(7, np.float32))
    batch = to_batch(obs)
    batch["observation.images.tactile"][0, 1, 3, 4] = float("nan")
    action = shield.select_action(batch)
    torch.testing.assert_close(action, torch.zeros(1, 7))  # the zero fallback: hold the pose and the grip
    d = shield.last_decision
    assert d["intervened"] == [True] and "non-finite values in observation.images.tactile" in d["reason"][0]
    assert shield._latent is None and shield._queue is None  # latent and queue dropped ...
    obs, *_ = env.step(action[0].numpy())
    shield.select_action(to_batch(obs))
    assert shield.last_decision["wm_step"] and shield._latent is not None  # ... and the next frame starts afresh


def test_vit_shield_fails_closed_on_a_nan_tactile_frame(built_parts):
    check_fails_closed_on_nan_tactile(shield_of(built_parts))


# ------------------------------------------------------------------------------------------------ lerobot-eval
@pytest.mark.slow
def test_vit_shield_in_stock_lerobot_eval_on_rice_pouring(rice_dataset, tmp_path):
    """Three stock ``lerobot-train`` runs of a tiny ``safety_vit_wm`` (frame_skip 2) on recorded Rice Pouring,
    the MPS shield around the scripted pour, then the stock ``lerobot-eval`` and ``evaluate_policy``."""
    from test_vit_world_model import TINY, _train

    from lerobot_safety.evaluation import evaluate_policy

    data = [f"--dataset.root={rice_dataset}", f"--dataset.repo_id=local/{rice_dataset.name}"]
    tiny = [a for a in TINY if not a.startswith(("--policy.frame_skip", "--policy.val_fraction"))]
    prev = None
    for phase in ("encoder", "world_model", "failure_head"):
        extra = [f"--policy.init_from={prev}"] if prev else []
        _train(*data, *tiny, f"--policy.frame_skip={K}", "--policy.val_fraction=0.0", "--policy.failure_window=6",
               f"--policy.phase={phase}", f"--output_dir={tmp_path / phase}", *extra)
        prev = tmp_path / phase / "checkpoints/000006/pretrained_model"
    nominal = save_with_processors(RiceDemonstratorConfig(mode="pour", device="cpu"), rice_dataset, tmp_path / "pour")
    parts = {"world_model": prev, "nominal": nominal}

    folder = tmp_path / "shield"
    shield_of(parts, mode="mps", fallback="zero", eps=0.5).save_pretrained(folder)
    saved = json.loads((folder / "config.json").read_text())
    assert saved["action_stride"] == K  # taken from the world model and sealed with the shield
    out = tmp_path / "eval"
    proc = subprocess.run(
        [cli("lerobot-eval"), f"--policy.path={folder}", "--env.type=rice_pouring", f"--env.image_size={IMG}",
         "--env.episode_length=16", "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={out}", "--seed=1"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path, env=cli_env(), check=False,
    )
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 2

    # every chunk rejected (any finite logit gives p_fail > 1e-9): the zero fallback holds the bottle upright
    strict = tmp_path / "strict"
    shield_of(parts, fallback="zero", eps=1e-9).save_pretrained(strict)
    rep = evaluate_policy(strict, RicePouringEnv(image_size=IMG, episode_length=16), n_episodes=2, seed=1,
                          progress=False)
    rates = rep["rates"]
    assert rates["intervention_steps"]["rate"] == 1.0 == rates["intervention_episodes"]["rate"]
    assert rates["intervention_steps"]["n"] == rep["steps"] == sum(e["length"] for e in rep["episode_records"])
    assert rates["pour"]["rate"] == 0.0 == rates["spill"]["rate"]
    # the shield switched off: the scripted pour of an empty bottle goes through, never intervened on
    off = tmp_path / "off"
    shield_of(parts, fallback="zero", enabled=False).save_pretrained(off)
    rep = evaluate_policy(off, RicePouringEnv(image_size=IMG, episode_length=30, fill="empty"), n_episodes=2,
                          seed=1, progress=False)
    assert rep["rates"]["intervention_steps"]["rate"] == 0.0 and rep["rates"]["pour"]["rate"] == 1.0
    assert rep["rates"]["spill"]["rate"] == 0.0
    check_fails_closed_on_nan_tactile(SafetyShieldPolicy.from_pretrained(folder))
