"""MPS safety shield around a LeRobot diffusion policy: decisions, fail-closed behaviour, save/load, eval."""

import json
import logging
import shutil
import subprocess

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import cli
from factories import save_with_processors, tiny_diffusion_config, tiny_rssm_config
from lerobot.envs.utils import preprocess_observation

import lerobot_safety.policies  # noqa: F401  (registers our policy types)
from lerobot_safety.evaluation import EpisodeRecord
from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy
from lerobot_safety.policies.unicycle_demonstrator.configuration_unicycle_demonstrator import (
    UnicycleDemonstratorConfig,
)
from lerobot_safety.reproduce.studies.thermal_unicycle.study import CONFIGS as TU_CONFIGS
from lerobot_safety.shields.calibrate import failure_inducing_score
from lerobot_safety.shields.mps import (
    chunk_max_failure_probability,
    failure_probability,
    mps_verdict,
    subsample_chunk,
)
from lerobot_safety.shields.nominal import IncompleteCheckpointError

IMG = 16


@pytest.fixture(scope="module")
def parts(tiny_unicycle_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("shield_parts")
    torch.manual_seed(0)
    nominal = save_with_processors(tiny_diffusion_config(IMG), tiny_unicycle_dataset, root / "diffusion")
    world_model = save_with_processors(tiny_rssm_config("mm", IMG), tiny_unicycle_dataset, root / "rssm")
    demo_cfg = UnicycleDemonstratorConfig(mode="stay", device="cpu")
    demonstrator = save_with_processors(demo_cfg, tiny_unicycle_dataset, root / "demonstrator")
    return {"nominal": nominal, "world_model": world_model, "demonstrator": demonstrator, "root": root}


def make_shield(parts, **kw) -> SafetyShieldPolicy:
    cfg = SafetyShieldConfig(nominal_path=str(parts[kw.pop("nominal", "nominal")]),
                             world_model_path=str(parts["world_model"]), device="cpu", **kw)
    return SafetyShieldPolicy(cfg)


def env_obs(seed=0, steps=0):
    env = gym.make("lerobot_safety/ThermalUnicycle-v0", image_size=IMG, init_distribution="closed_loop",
                   disable_env_checker=True)
    obs, _ = env.reset(seed=seed)
    return env, obs


def to_batch(obs) -> dict:
    return preprocess_observation({"pixels": {k: v[None] for k, v in obs["pixels"].items()},
                                   "agent_pos": obs["agent_pos"][None]})


def run(shield, steps=10, seed=0):
    env, obs = env_obs(seed)
    shield.reset()
    actions, decisions = [], []
    for _ in range(steps):
        a = shield.select_action(to_batch(obs))
        actions.append(a.clone())
        decisions.append(shield.last_decision)
        obs, *_ = env.step(a[0].numpy())
    return torch.cat(actions), decisions


def test_failure_probability_and_verdict_by_hand():
    # sigmoid(-l / tau): l = 0 -> 0.5; l = 2, tau = 1 -> 1 / (1 + e^2) = 0.1192
    p = failure_probability(torch.tensor([0.0, 2.0, -2.0]))
    np.testing.assert_allclose(p.numpy(), [0.5, 0.11920292, 0.88079708], rtol=1e-6)
    v = mps_verdict(torch.tensor([[0.3, 0.1], [0.6, float("nan")], [0.2, 0.25]]), eps=0.25)
    assert v.accepted.tolist() == [True, False, True]  # best candidates 0.1 < .25, 0.6 (NaN never), 0.2
    assert v.candidate.tolist() == [1, 0, 0]
    disabled = mps_verdict(torch.tensor([0.99, float("nan")]), eps=1.0)
    assert disabled.accepted.tolist() == [True, False]
    chunk = torch.arange(16.0).reshape(1, 16, 1)
    assert subsample_chunk(chunk, 2, horizon=8)[0, :, 0].tolist() == [0, 2, 4, 6, 8, 10, 12, 14]


def test_chunk_score_matches_a_manual_rollout(parts):
    shield = make_shield(parts)
    rssm = shield.wm.model.rssm  # the manual rollout uses the RSSM core, the shield its protocol adapter
    state = rssm.initial_state(3)
    chunks = torch.randn(3, 2, 6, 2)
    got = chunk_max_failure_probability(shield.wm.model, rssm.features(state), chunks, temperature=0.5)
    for b in range(3):
        for c in range(2):
            start = state.map(lambda x, b=b: x[b : b + 1])
            states = rssm.imagine(start, chunks[b : b + 1, c], sample=False)
            want = torch.sigmoid(-rssm.margin(rssm.features(states)) / 0.5).max()
            assert got[b, c].item() == pytest.approx(want.item(), rel=1e-5)


def test_accepted_chunk_is_executed_in_order_then_replanned(parts):
    shield = make_shield(parts, enabled=False, n_execute=8)
    chunks = []
    original = shield.chunker.chunk
    shield.chunker.chunk = lambda batch: chunks.append(original(batch)) or chunks[-1]
    actions, decisions = run(shield, steps=10)
    assert [d["replanned"][0] for d in decisions] == [True] + [False] * 7 + [True, False]
    assert all(not d["intervened"][0] for d in decisions)
    executed_env_chunk = shield.nominal_post(chunks[0]).cpu()[0, :8]
    torch.testing.assert_close(actions[:8], executed_env_chunk)
    assert np.isfinite(decisions[0]["max_p_fail"][0]) and np.isnan(decisions[1]["max_p_fail"][0])


def test_rejected_chunk_executes_the_fallback_in_env_units(parts):
    shield = make_shield(parts, eps=1e-9, fallback="zero")
    actions, decisions = run(shield, steps=3)
    assert all(d["intervened"][0] and d["replanned"][0] for d in decisions)  # replans every step
    assert "max_p_fail" in decisions[0]["reason"][0] and ">= eps" in decisions[0]["reason"][0]
    torch.testing.assert_close(actions, torch.zeros(3, 2))  # zero motion in env units...
    wm_zero = shield._from_wm(torch.zeros(1, 2))
    assert not torch.allclose(wm_zero, torch.zeros(1, 2)), "...which is not the normalised zero"
    hold = make_shield(parts, eps=1e-9, fallback="hold")
    actions, decisions = run(hold, steps=3)
    torch.testing.assert_close(actions, torch.zeros(3, 2))  # nothing executed before: hold = zeros, said why
    assert "no previous action" in decisions[0]["reason"][0]


@pytest.mark.parametrize("fault", ["nan", "missing", "shape", "world_model", "empty_chunk", "nominal"])
def test_fail_closed(parts, fault, caplog):
    shield = make_shield(parts, enabled=False)
    _, obs = env_obs()
    batch = to_batch(obs)
    if fault == "nan":
        batch["observation.state"][0, 1] = float("nan")
    elif fault == "missing":
        del batch["observation.images.ir"]
    elif fault == "shape":
        batch["observation.images.rgb"] = batch["observation.images.rgb"][:, :, :8]
    elif fault == "world_model":
        shield.wm.model.filter_step = lambda *a, **k: (_ for _ in ()).throw(RuntimeError("WM exploded"))
    elif fault == "empty_chunk":
        shield.chunker.chunk = lambda b: torch.zeros(1, 0, 2)
    elif fault == "nominal":
        shield.chunker.chunk = lambda b: torch.full((1, 16, 2), float("nan"))
    with caplog.at_level(logging.WARNING):
        action = shield.select_action(batch)
    torch.testing.assert_close(action, torch.zeros(1, 2))
    d = shield.last_decision
    assert d["intervened"] == [True]
    expected = {"nan": "non-finite values in observation.state", "missing": "missing modality observation.images.ir",
                "shape": "shape mismatch", "world_model": "WM exploded", "empty_chunk": "empty or malformed",
                "nominal": "NaN"}[fault]
    assert expected in d["reason"][0] and expected in caplog.text
    assert shield._queue is None, "queued actions are dropped after a fault"


def test_save_load_identical_decisions_and_missing_weights_are_errors(parts, tmp_path):
    shield = make_shield(parts, eps=0.6)
    folder = tmp_path / "shield"
    shield.save_pretrained(folder)
    assert {"config.json", "nominal", "world_model", "policy_preprocessor.json"} <= {p.name for p in folder.iterdir()}
    assert json.loads((folder / "config.json").read_text())["nominal_path"] == "nominal"
    torch.manual_seed(3)
    a1, d1 = run(shield, steps=9)
    reloaded = SafetyShieldPolicy.from_pretrained(folder)
    torch.manual_seed(3)
    a2, d2 = run(reloaded, steps=9)
    torch.testing.assert_close(a1, a2)
    assert [d["reason"] for d in d1] == [d["reason"] for d in d2]
    np.testing.assert_allclose([d["max_p_fail"] for d in d1], [d["max_p_fail"] for d in d2])

    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    (broken / "world_model" / "model.safetensors").unlink()
    with pytest.raises((IncompleteCheckpointError, FileNotFoundError)):
        SafetyShieldPolicy.from_pretrained(broken)
    shutil.rmtree(broken / "nominal")
    with pytest.raises(FileNotFoundError, match="not self-contained"):
        SafetyShieldPolicy.from_pretrained(broken)


def test_truncated_checkpoint_is_an_error(parts, tmp_path):
    from safetensors.torch import load_file, save_file

    bad = tmp_path / "nominal_bad"
    shutil.copytree(parts["nominal"], bad)
    state = load_file(str(bad / "model.safetensors"))
    state.pop(sorted(state)[0])
    save_file(state, str(bad / "model.safetensors"))
    with pytest.raises(IncompleteCheckpointError, match="missing"):
        make_shield({**parts, "bad": bad}, nominal="bad")


def test_failure_inducing_score_picks_the_last_accepted_chunk_before_the_failure():
    status = [{"unsafe": False}] * 5 + [{"unsafe": True}] * 2
    decisions = [
        {"replanned": True, "intervened": False, "max_p_fail": 0.2},
        {"replanned": False, "intervened": False, "max_p_fail": float("nan")},
        {"replanned": True, "intervened": False, "max_p_fail": 0.4},  # t = 2
        {"replanned": False, "intervened": False, "max_p_fail": float("nan")},
        {"replanned": True, "intervened": False, "max_p_fail": 0.7},  # t = 4: x_5 unsafe -> first_violation 4
        {"replanned": True, "intervened": False, "max_p_fail": 0.9},
    ]
    rec = EpisodeRecord(seed=0, length=6, status=status, decisions=decisions)
    assert rec.first_violation == 4
    assert failure_inducing_score(rec) == 0.7
    safe = EpisodeRecord(seed=0, length=3, status=[{"unsafe": False}] * 4, decisions=decisions[:3])
    assert failure_inducing_score(safe) is None


def test_calibrate_cli_writes_eps_and_report(parts, tmp_path):
    """Generic nominal (the "stay" demonstrator, 1-action chunks): it never leaves the disk, so every
    closed-loop episode fails."""
    folder = tmp_path / "shield"
    make_shield(parts, nominal="demonstrator").save_pretrained(folder)
    cmd = [cli("lerobot-safety"), "calibrate", f"--policy.path={folder}", "--env.type=thermal_unicycle",
           f"--env.image_size={IMG}", "--env.episode_length=180", "--alpha=0.5", "--episodes=3",
           "--heldout-episodes=2", "--batch-size=3", "--seed=1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((folder / "calibration" / "calibration_report.json").read_text())
    saved = json.loads((folder / "config.json").read_text())
    # heat starts >= 0.55 and rises 0.0015 per step inside: 180 steps inside reach >= 0.82 > 0.8
    assert report["calibration_failures"] == 3 and report["heldout_failures"] == 2
    scores = sorted(report["scores"])
    # n = 3, alpha = 0.5: k = ceil(4 * 0.5) = 2 -> q = 2nd smallest s = 1 - (2nd largest score)
    assert report["k"] == 2 and saved["eps"] == pytest.approx(scores[1])
    assert saved["enabled"] is True and saved["calibration"]["alpha"] == 0.5
    lo, hi = report["false_acceptance_ci"]
    assert lo <= report["false_acceptance_rate"] <= hi
    assert (folder / "calibration" / "calibration_scores.png").stat().st_size > 0
    too_few = subprocess.run([*cmd[:7], "--alpha=0.05", "--episodes=3"], capture_output=True, text=True, timeout=600)
    assert too_few.returncode == 2 and "at least 19" in too_few.stderr
    assert json.loads((folder / "config.json").read_text()) == saved, "a failed calibration writes nothing"


def test_stock_lerobot_eval_runs_the_shielded_diffusion_policy(parts, tmp_path):
    folder = tmp_path / "shield"
    make_shield(parts, eps=0.6).save_pretrained(folder)
    out = tmp_path / "eval"
    proc = subprocess.run(
        [cli("lerobot-eval"), f"--policy.path={folder}", "--env.type=thermal_unicycle", f"--env.image_size={IMG}",
         "--env.episode_length=20", "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((out / "eval_info.json").read_text())["overall"]["n_episodes"] == 2


def test_shield_cli_with_a_ready_config(parts, tmp_path):
    out = tmp_path / "cli_shield"
    proc = subprocess.run([cli("lerobot-safety"), "shield", "--config", str(TU_CONFIGS / "shield_mps_cpu.json"),
                           "--nominal", str(parts["nominal"]), "--world-model", str(parts["world_model"]),
                           "--eps", "0.25", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    shield = SafetyShieldPolicy.from_pretrained(out)
    assert shield.config.eps == 0.25 and shield.config.rollout_horizon == 16 and shield.config.n_execute == 8


@pytest.mark.parametrize("profile", ["cpu", "paper"])
def test_nominal_diffusion_configs_use_rgb_and_state_only(profile):
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    raw = json.loads((TU_CONFIGS / f"diffusion_nominal_{profile}.json").read_text())
    cfg = draccus.decode(PreTrainedConfig, raw["policy"])
    assert set(cfg.input_features) == {"observation.images.rgb", "observation.state"}
    assert cfg.pretrained_backbone_weights is None
    # the whole chunk is horizon - (n_obs_steps - 1) = 16 actions; 8 are executed
    assert cfg.horizon - (cfg.n_obs_steps - 1) == 16 and cfg.n_action_steps == 8
