"""The RSSM on a world-model clock of ``frame_skip = k`` env steps (:mod:`lerobot_safety.world_models.base`).

Definition under test: the model's step from the frame at env step ``t`` to the one at ``t + k`` takes the
single env action ``a_t``; training windows take frames and actions at offsets ``0, k, 2k, ...``. So a shield
around a ``k = 2`` RSSM filters at env steps ``0, 2, 4, ...`` with the action executed at the previous
world-model step, and an MPS rollout of a chunk ``c`` imagines ``c[0], c[2], c[4], ...``.
"""

from __future__ import annotations

import json

import gymnasium as gym
import pytest
import torch
from factories import save_with_processors, tiny_rssm_config
from lerobot.envs.utils import preprocess_observation

import lerobot_safety.policies  # noqa: F401  (registers our policy types)
from lerobot_safety.hj import HJNetworks, save_hj_networks
from lerobot_safety.policies.hj_filter.configuration_hj_filter import HJFilterConfig, saved_frame_skip
from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy
from lerobot_safety.policies.unicycle_demonstrator.configuration_unicycle_demonstrator import (
    UnicycleDemonstratorConfig,
)
from lerobot_safety.shields.mps import chunk_max_failure_probability
from lerobot_safety.world_models.loading import load_world_model

IMG, K = 16, 2


def test_config_frame_skip_is_validated_and_strides_the_training_windows():
    cfg = tiny_rssm_config("mm", IMG)
    assert cfg.frame_skip == 1 and cfg.observation_delta_indices == [0, 1, 2, 3] == cfg.action_delta_indices
    cfg = tiny_rssm_config("mm", IMG)
    cfg.frame_skip = 3
    assert cfg.observation_delta_indices == [0, 3, 6, 9] == cfg.action_delta_indices  # seq_len 4, 3 apart
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match="frame_skip"):
            type(cfg)(**{**{f: getattr(cfg, f) for f in ("input_modalities", "reconstruction_targets")},
                         "frame_skip": bad, "device": "cpu", "push_to_hub": False})


@pytest.fixture(scope="module")
def parts(tiny_unicycle_dataset, tmp_path_factory):
    """A tiny untrained MM RSSM with frame_skip 2 (these tests check the clock, not the predictions), random HJ
    networks on its latents and the 'stay' demonstrator as the nominal."""
    root = tmp_path_factory.mktemp("rssm_k2_parts")
    torch.manual_seed(0)
    cfg = tiny_rssm_config("mm", IMG)
    cfg.frame_skip = K
    wm = save_with_processors(cfg, tiny_unicycle_dataset, root / "rssm_k2")
    nominal = save_with_processors(UnicycleDemonstratorConfig(mode="stay", device="cpu"), tiny_unicycle_dataset,
                                   root / "stay")
    loaded = load_world_model(wm)
    nets = HJNetworks(loaded.model.latent_dim, loaded.model.action_dim, [8], [8], -torch.ones(2), torch.ones(2))
    save_hj_networks(nets, root / "hj.safetensors")
    return {"world_model": wm, "nominal": nominal, "hj": root / "hj.safetensors", "dataset": tiny_unicycle_dataset}


def test_saved_frame_skip_reaches_the_loader_and_the_hj_segments(parts):
    assert json.loads((parts["world_model"] / "config.json").read_text())["frame_skip"] == K
    loaded = load_world_model(parts["world_model"])
    assert loaded.model.frame_skip == K
    assert saved_frame_skip(parts["world_model"]) == K
    hj = HJFilterConfig(world_model_path=str(parts["world_model"]), segment_len=5, device="cpu")
    assert hj.observation_delta_indices == [0, 2, 4, 6, 8] == hj.action_delta_indices  # 5 world-model steps


def test_mps_score_of_a_k2_rssm_is_the_rollout_of_every_other_action(parts):
    loaded = load_world_model(parts["world_model"])
    model, rssm = loaded.model, loaded.policy.model
    torch.manual_seed(1)
    latent = torch.randn(3, model.latent_dim)
    chunk = torch.randn(3, 8, 2)
    score = chunk_max_failure_probability(model, latent, chunk, 0.7, action_stride=K)
    # the definition, on the pure-torch RSSM: imagine c[0], c[2], c[4], c[6]; max_k sigmoid(-l / tau)
    states = rssm.imagine(model.state(latent), chunk[:, 0::2])
    expected = torch.sigmoid(-rssm.margin(rssm.features(states)) / 0.7).amax(1)
    torch.testing.assert_close(score, expected)
    odd_changed = chunk.clone()
    odd_changed[:, 1::2] += 5.0  # actions between world-model steps are never seen
    torch.testing.assert_close(chunk_max_failure_probability(model, latent, odd_changed, 0.7, action_stride=K), score)
    assert not torch.allclose(chunk_max_failure_probability(model, latent, chunk, 0.7, action_stride=1), score)


def to_batch(obs) -> dict:
    return preprocess_observation({"pixels": {k: v[None] for k, v in obs["pixels"].items()},
                                   "agent_pos": obs["agent_pos"][None]})


def run_recorded(shield: SafetyShieldPolicy, monkeypatch, steps: int) -> tuple[list, list, list]:
    """Run the shield ``steps`` env steps; record its world model's filter_step and imagine calls."""
    model = shield.wm.model
    filtered, imagined = [], []
    orig_filter, orig_imagine = model.filter_step, model.imagine
    monkeypatch.setattr(model, "filter_step", lambda z, o, a: filtered.append((z is None, a)) or orig_filter(z, o, a))
    monkeypatch.setattr(model, "imagine", lambda z, a, sample=False: imagined.append(a) or orig_imagine(z, a, sample))
    env = gym.make("lerobot_safety/ThermalUnicycle-v0", image_size=IMG, init_distribution="closed_loop",
                   disable_env_checker=True)
    obs, _ = env.reset(seed=0)
    shield.reset()
    executed = []
    for _ in range(steps):
        action = shield.select_action(to_batch(obs))
        executed.append(action[0])
        obs, *_ = env.step(action[0].numpy())
    return filtered, imagined, executed


def check_filtered_on_the_clock(shield, filtered, executed, steps):
    wm_steps = list(range(0, steps, K))
    assert [d["wm_step"] for d in shield.decision_log] == [t % K == 0 for t in range(steps)]
    assert len(filtered) == len(wm_steps) and [f[0] for f in filtered] == [True] + [False] * (len(wm_steps) - 1)
    for (_, prev), t in zip(filtered[1:], wm_steps[:-1], strict=True):  # a_t of the step t -> t + k
        torch.testing.assert_close(prev, shield._to_wm(executed[t][None]))


def test_mps_shield_around_a_k2_rssm_filters_every_other_step_and_imagines_every_other_action(parts, monkeypatch):
    shield = SafetyShieldPolicy(SafetyShieldConfig(nominal_path=str(parts["nominal"]), device="cpu", enabled=False,
                                                   world_model_path=str(parts["world_model"]), n_execute=4))
    assert shield.frame_skip == K
    lo, hi = (torch.as_tensor(shield._wm_normalizer.stats["action"][s], dtype=torch.float32) for s in ("min", "max"))
    chunk_env = lo + (hi - lo) * torch.linspace(0.1, 0.9, 8)[:, None]  # 8 distinct actions inside the data range
    monkeypatch.setattr(shield.chunker, "chunk", lambda batch: chunk_env[None])
    filtered, imagined, executed = run_recorded(shield, monkeypatch, steps=8)
    torch.testing.assert_close(torch.stack(executed), chunk_env[[0, 1, 2, 3, 0, 1, 2, 3]])  # replans at 0 and 4
    check_filtered_on_the_clock(shield, filtered, executed, 8)
    assert len(imagined) == 2  # both replans are at world-model steps: the chunk's actions 0, 2, 4, 6
    for a in imagined:
        torch.testing.assert_close(a[0], shield._to_wm(chunk_env[[0, 2, 4, 6]]))


def test_least_restrictive_shield_around_a_k2_rssm_filters_every_other_step(parts, monkeypatch):
    shield = SafetyShieldPolicy(SafetyShieldConfig(mode="least_restrictive", nominal_path=str(parts["nominal"]),
                                                   world_model_path=str(parts["world_model"]),
                                                   hj_path=str(parts["hj"]), q_eps=0.3, device="cpu"))
    assert shield.frame_skip == K
    filtered, imagined, executed = run_recorded(shield, monkeypatch, steps=7)
    check_filtered_on_the_clock(shield, filtered, executed, 7)
    assert imagined == []  # the least-restrictive filter reads Q(z, a); it never imagines


def test_least_restrictive_decisions_carry_the_margin_of_the_latent_they_used(parts, monkeypatch):
    shield = SafetyShieldPolicy(SafetyShieldConfig(mode="least_restrictive", nominal_path=str(parts["nominal"]),
                                                   world_model_path=str(parts["world_model"]),
                                                   hj_path=str(parts["hj"]), q_eps=0.3, device="cpu"))
    model, rssm = shield.wm.model, shield.wm.policy.model
    latents = []
    orig = model.filter_step
    monkeypatch.setattr(model, "filter_step", lambda z, o, a: latents.append(orig(z, o, a)) or latents[-1])
    run_recorded(shield, monkeypatch, steps=5)
    assert len(latents) == 3  # world-model steps at env steps 0, 2, 4
    # the definition on the pure-torch RSSM: l(features(state(z))) of the latent of the last world-model step
    with torch.no_grad():
        expected = [float(rssm.margin(rssm.features(model.state(latents[t // K])))[0]) for t in range(5)]
    got = [d["margin"][0] for d in shield.decision_log]
    assert got == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert got[0] == got[1] and got[2] == got[3]  # held between world-model steps
    assert len({round(v, 6) for v in got[::K]}) > 1  # and the latents differ, so equality is not trivial
    # a fault: no latent was used, so no margin (NaN), and the decision record says so
    bad = to_batch(gym.make("lerobot_safety/ThermalUnicycle-v0", image_size=IMG, init_distribution="closed_loop",
                            disable_env_checker=True).reset(seed=0)[0])
    bad["observation.state"] = bad["observation.state"] * float("nan")
    shield.select_action(bad)
    assert shield.last_decision["intervened"] == [True] and torch.isnan(torch.tensor(shield.last_decision["margin"])).all()


# ------------------------------------------------------------------------------------------------ lerobot-train
@pytest.mark.slow
def test_stock_lerobot_train_trains_a_k3_rssm_on_windows_of_every_third_frame(tiny_unicycle_dataset, tmp_path):
    """4 steps of the stock ``lerobot-train`` with ``--policy.frame_skip=3``; then the run's own saved
    ``train_config.json`` through LeRobot's own dataset factory gives the windows the run trained on."""
    import subprocess

    import numpy as np
    from conftest import REPO_ROOT, cli, cli_env
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_dataset

    from lerobot_safety.reproduce.configs import config_path

    root, k, seq = tiny_unicycle_dataset, 3, 4
    out = tmp_path / "run"
    args = [f"--config_path={config_path('thermal_unicycle/rssm_mm_cpu')}", f"--dataset.root={root}",
            f"--dataset.repo_id=local/{root.name}", f"--output_dir={out}", "--steps=4", "--save_freq=4", "--log_freq=2",
            "--batch_size=16", "--num_workers=0", f"--policy.image_size={IMG}", f"--policy.seq_len={seq}",
            f"--policy.frame_skip={k}", "--policy.cnn_depth=4", "--policy.cnn_multipliers=[1,2]",
            "--policy.mlp_layers=1", "--policy.mlp_units=16", "--policy.deter=16", "--policy.stoch=4",
            "--policy.hidden=16", "--policy.margin_units=16", "--policy.val_fraction=0.25"]
    proc = subprocess.run([cli("lerobot-train"), *args], env=cli_env(), capture_output=True, text=True, timeout=300,
                          check=False, cwd=REPO_ROOT)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    ckpt = out / "checkpoints" / "000004"
    assert json.loads((ckpt / "pretrained_model" / "config.json").read_text())["frame_skip"] == k
    assert load_world_model(ckpt / "pretrained_model").model.frame_skip == k
    assert "val_loss" in log  # the validation episodes' strided windows reached forward()

    cfg = TrainPipelineConfig.from_pretrained(ckpt / "pretrained_model")
    dataset = make_dataset(cfg)
    raw = dataset.hf_dataset.with_format("numpy")
    state, episode = np.stack(raw["observation.state"]), np.asarray(raw["episode_index"])
    starts = {int(e): int(np.flatnonzero(episode == e)[0]) for e in np.unique(episode)}
    ends = {e: int(np.flatnonzero(episode == e)[-1]) + 1 for e in starts}
    checked_pad = False
    for i in (0, 5, ends[0] - 5, starts[1] + 2):  # windows inside an episode and ones running past its end
        item = dataset[i]
        ep = int(item["episode_index"])
        offsets = [i + k * j for j in range(seq)]
        pad = item["observation.state_is_pad"].numpy()
        np.testing.assert_array_equal(pad, [o >= ends[ep] for o in offsets])
        np.testing.assert_array_equal(item["action_is_pad"].numpy(), pad)
        for j, o in enumerate(offsets):
            if not pad[j]:  # frame i + 3j of the same episode
                np.testing.assert_allclose(item["observation.state"][j].numpy(), state[o], rtol=0, atol=0)
        checked_pad |= bool(pad.any())
    assert checked_pad, "precondition: one window ran past an episode's end"
