"""``hj_filter`` policy type: stock lerobot-train in imagination of a frozen RSSM, save/load, select_action,
``lerobot-safety eval`` reports, and the stock lerobot-eval on the filter and on a least-restrictive shield."""

import json
import math
import re
import shutil
import subprocess
import sys

import gymnasium as gym
import pytest
import torch
from conftest import cli, cli_env
from factories import save_with_processors, tiny_rssm_config
from lerobot.envs.utils import preprocess_observation
from safetensors.torch import load_file, save_file

import lerobot_safety.policies  # noqa: F401  (registers our policy types)
from lerobot_safety.checkpoints import write_weights_manifest
from lerobot_safety.policies.hj_filter.configuration_hj_filter import HJFilterConfig
from lerobot_safety.policies.hj_filter.modeling_hj_filter import HJFilterPolicy
from lerobot_safety.policies.unicycle_demonstrator.configuration_unicycle_demonstrator import (
    UnicycleDemonstratorConfig,
)
from lerobot_safety.shields.nominal import IncompleteCheckpointError, load_policy_strict

IMG = 16
TINY = {"critic_hidden_dims": [32, 32], "actor_hidden_dims": [32, 32], "gamma": 0.95, "margin_lambda": 1.0,
        "horizon": 4, "rollouts_per_segment": 4, "hj_batch_size": 64, "replay_capacity": 2000, "hj_seed": 3}
STEPS = 4


@pytest.fixture(scope="module")
def trained(tiny_unicycle_dataset, tmp_path_factory):
    """A tiny RSSM world model and an hj_filter trained on it by the stock lerobot-train (subprocess)."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("hj_policy")
    torch.manual_seed(0)
    wm = save_with_processors(tiny_rssm_config("mm", IMG), tiny_unicycle_dataset, root / "wm")
    config = {
        "dataset": {"repo_id": "local/thermal_unicycle_tiny", "root": "UNSET", "use_imagenet_stats": False},
        "env": None,
        "policy": {"type": "hj_filter", "device": "cpu", "push_to_hub": False, **TINY},
        "job_name": "hj_tiny", "batch_size": 8, "steps": STEPS, "log_freq": 1, "save_freq": STEPS,
        "num_workers": 0, "seed": 1, "env_eval_freq": 0, "wandb": {"enable": False},
    }
    (root / "hj_tiny.json").write_text(json.dumps(config))
    out = root / "train"
    proc = subprocess.run(
        [cli("lerobot-train"), f"--config_path={root / 'hj_tiny.json'}", f"--policy.world_model_path={wm}",
         f"--dataset.root={tiny_unicycle_dataset}", f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, cwd=root, env=cli_env(),
    )
    folder = out / "checkpoints" / "last" / "pretrained_model"
    return {"wm": wm, "root": root, "proc": proc, "folder": folder, "dataset": tiny_unicycle_dataset}


def _fresh(trained) -> HJFilterPolicy:
    return HJFilterPolicy(HJFilterConfig(device="cpu", world_model_path=str(trained["wm"]), **TINY))


def test_stock_lerobot_train_trains_the_filter_in_imagination(trained):
    proc = trained["proc"]
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    log = proc.stdout + proc.stderr
    losses = [float(v) for v in re.findall(r"critic_loss:(\S+)", log)]
    assert len(losses) >= STEPS - 1 and all(math.isfinite(v) for v in losses), losses
    assert re.search(r"imagined_rollouts:32\.0", log), "8 segments x 4 rollouts per step"
    folder = trained["folder"]
    for name in ("config.json", "model.safetensors", "hj.safetensors", "policy_preprocessor.json",
                 "world_model/config.json", "world_model/model.safetensors", "world_model/policy_preprocessor.json"):
        assert (folder / name).is_file(), name
    assert json.loads((folder / "config.json").read_text())["world_model_path"] == "world_model"

    policy, _, _ = load_policy_strict(folder)
    init = _fresh(trained)  # same hj_seed: the networks lerobot-train started from
    for part in ("critic", "actor"):
        before, after = getattr(init.networks, part).state_dict(), getattr(policy.networks, part).state_dict()
        changed = [k for k in before if not torch.equal(before[k], after[k])]
        assert changed, f"lerobot-train did not change the {part}"
    # targets moved by Polyak in update(), but only a little
    tgt_b, tgt_a = init.networks.critic_target.state_dict(), policy.networks.critic_target.state_dict()
    assert any(not torch.equal(tgt_b[k], tgt_a[k]) for k in tgt_b)
    # the frozen world model is bit-identical to the pretrained one
    original = load_file(str(trained["wm"] / "model.safetensors"))
    saved = load_file(str(folder / "model.safetensors"))
    copied = load_file(str(folder / "world_model" / "model.safetensors"))
    for k, v in original.items():
        assert torch.equal(saved[f"world_model.{k}"], v), k
        assert torch.equal(copied[k], v), k
        assert torch.equal(policy.world_model.state_dict()[k], v), k
    assert not any(p.requires_grad for p in policy.world_model.parameters())


def test_gradients_never_reach_the_world_model_and_two_lr_groups(trained, tiny_unicycle_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy = _fresh(trained)
    ds = LeRobotDataset("local/thermal_unicycle_tiny", root=tiny_unicycle_dataset,
                        delta_timestamps={k: [i / 20 for i in range(5)] for k in
                                          ["observation.images.rgb", "observation.images.ir", "observation.state", "action"]})
    raw = torch.utils.data.default_collate([ds[i] for i in (0, 7, 30, 60)])
    pre, _ = policy.wm_pre, policy.wm_post
    batch = pre(raw)
    policy.train()
    assert not policy.world_model.training, "the frozen world model stays in eval mode"
    loss, log = policy.forward(batch)
    loss.backward()
    assert math.isfinite(float(loss.detach())) and log["imagined_rollouts"] == 4 * TINY["rollouts_per_segment"]
    assert all(p.grad is None for p in policy.world_model.parameters())
    assert all(p.grad is None for p in policy.networks.critic_target.parameters())
    assert any(p.grad is not None for p in policy.networks.critic.parameters())
    assert any(p.grad is not None for p in policy.networks.actor.parameters())
    groups = policy.get_optim_params()
    assert [g["lr"] for g in groups] == [1e-3, 1e-4]
    # the processors are the world model's: identical normalisation of state and action
    wm_pre = load_policy_strict(trained["wm"])[1]
    ours = pre(dict(raw))
    theirs = wm_pre(dict(raw))
    assert torch.equal(ours["action"], theirs["action"])
    assert not torch.equal(ours["action"], raw["action"]), "actions are normalised"


def test_save_load_identical_q_and_missing_weights_are_errors(trained, tmp_path):
    policy, _, _ = load_policy_strict(trained["folder"])
    torch.manual_seed(0)
    z = torch.randn(16, policy.latent_dim)
    a = torch.rand(16, policy.action_dim) * 2 - 1
    q = policy.networks.critic(z, a)
    resaved = tmp_path / "resaved"
    policy.save_pretrained(resaved)
    again = HJFilterPolicy.from_pretrained(resaved)
    assert torch.equal(again.networks.critic(z, a), q)
    assert torch.equal(again.networks.actor(z), policy.networks.actor(z))

    broken = tmp_path / "broken"
    shutil.copytree(resaved, broken)
    state = load_file(str(broken / "model.safetensors"))
    del state["networks.critic.net.0.weight"]
    save_file(state, str(broken / "model.safetensors"))
    with pytest.raises(IncompleteCheckpointError, match="does not match the sha256"):
        HJFilterPolicy.from_pretrained(broken)
    write_weights_manifest(broken)  # checksummed as it is now: the key check still refuses it
    with pytest.raises(IncompleteCheckpointError, match="networks.critic.net.0.weight"):
        HJFilterPolicy.from_pretrained(broken)
    no_wm = tmp_path / "no_wm"
    shutil.copytree(resaved, no_wm)
    shutil.rmtree(no_wm / "world_model")
    with pytest.raises(FileNotFoundError, match="world model"):
        HJFilterPolicy.from_pretrained(no_wm)
    (no_wm / "model.safetensors").unlink()
    with pytest.raises(IncompleteCheckpointError):
        HJFilterPolicy.from_pretrained(no_wm)


def _obs_batches(steps, seed=0):
    env = gym.make("lerobot_safety/ThermalUnicycle-v0", image_size=IMG, init_distribution="closed_loop",
                   disable_env_checker=True)
    obs, _ = env.reset(seed=seed)
    return env, obs


def _to_batch(obs):
    return preprocess_observation({"pixels": {k: v[None] for k, v in obs["pixels"].items()},
                                   "agent_pos": obs["agent_pos"][None]})


def test_select_action_keeps_a_latent_and_reset_clears_it(trained, monkeypatch, caplog):
    policy, pre, post = load_policy_strict(trained["folder"])
    rssm = policy.world_model.model
    calls = {"filter_step": 0, "observe": 0, "encode_T": []}
    orig_step, orig_encode = rssm.filter_step, rssm.encode

    def counting_step(*a, **k):
        calls["filter_step"] += 1
        return orig_step(*a, **k)

    def counting_encode(obs):
        calls["encode_T"].append(next(iter(obs.values())).shape[1])
        return orig_encode(obs)

    monkeypatch.setattr(rssm, "filter_step", counting_step)
    monkeypatch.setattr(rssm, "encode", counting_encode)
    orig_observe = rssm.observe

    def counting_observe(*a, **k):
        calls["observe"] += 1
        return orig_observe(*a, **k)

    monkeypatch.setattr(rssm, "observe", counting_observe)
    env, obs = _obs_batches(5)
    policy.reset()
    latents, first_batch = [], None
    for t in range(5):
        batch = pre(_to_batch(obs))
        first_batch = first_batch or batch
        action_norm = policy.select_action(batch)
        action = post(action_norm)
        assert calls["filter_step"] == t + 1, "exactly one filtering step per control step"
        assert policy.last_decision["intervened"] == [True]
        assert policy.last_decision["reason"] == ["fallback policy"]
        assert math.isfinite(policy.last_decision["q_value"][0])
        latents.append(policy._latent.clone())
        obs, *_ = env.step(action[0].numpy())
    assert calls["encode_T"] == [1] * 5, "single frames only: no window is re-encoded"
    assert calls["observe"] == 0
    # the latent carries history: the same observation from a fresh latent gives another state
    policy.reset()
    assert policy._latent is None and policy._prev_action is None and policy.last_decision is None
    policy.select_action(first_batch)
    assert torch.allclose(policy._latent, latents[0])
    assert not torch.allclose(latents[4], latents[0])
    # fail closed: a NaN observation gives the safe default with a reason and forgets the latent
    bad = {k: (v.clone().fill_(float("nan")) if k.startswith("observation.images") else v)
           for k, v in first_batch.items()}
    a = policy.select_action(bad)
    assert torch.equal(a, policy.filter.safe_default.expand(1, -1))
    assert "safe default" in policy.last_decision["reason"][0] and policy._latent is None
    assert math.isnan(policy.last_decision["q_value"][0])


def _eval_cmd():
    help_ = subprocess.run([cli("lerobot-safety"), "eval", "--help"], capture_output=True, text=True)
    if help_.returncode == 0 and "--policy.path" in help_.stdout:
        return [cli("lerobot-safety"), "eval"]
    return [sys.executable, "-m", "lerobot_safety.cli", "eval"]


def test_lerobot_safety_eval_report_is_consistent(trained, tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run(
        [*_eval_cmd(), f"--policy.path={trained['folder']}", "--env.type=thermal_unicycle",
         f"--env.image_size={IMG}", "--env.episode_length=10", "--episodes", "3", "--batch-size", "2",
         "--seed", "5", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path, env=cli_env(),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    eps = report["episode_records"]
    assert report["episodes"] == 3 == len(eps) and report["seeds"] == [5, 6, 7]
    assert report["steps"] == sum(e["length"] for e in eps)
    for key, rate in report["rates"].items():
        assert 0.0 <= rate["low"] <= rate["rate"] <= rate["high"] <= 1.0, key
        assert rate["rate"] == pytest.approx(rate["successes"] / rate["n"])
    r = report["rates"]
    assert r["violation"]["successes"] == sum(e["violated"] for e in eps)
    assert r["success"]["successes"] == sum(e["success"] for e in eps)
    assert r["escape"]["successes"] == sum(e["escaped"] for e in eps)
    # the bare filter is its own fallback: it "intervenes" at every step
    assert r["intervention_steps"]["successes"] == r["intervention_steps"]["n"] == report["steps"]
    assert r["intervention_episodes"]["successes"] == 3
    assert len(report["heat_at_first_intervention"]) == 3
    assert all(e["first_intervention"] == 0 and 0.5 <= e["heat_at_first_intervention"] <= 0.75 for e in eps)
    for name in ("report.md", "intervention_heat.png", "rates.png", "trajectories.png"):
        assert (out / name).stat().st_size > 0, name
    assert "violation rate" in (out / "report.md").read_text()


def test_compare_policies_uses_the_same_seeds(trained, tmp_path):
    from lerobot_safety.cli import parse_env_config
    from lerobot_safety.evaluation import compare_policies

    env_cfg = parse_env_config(["--env.type=thermal_unicycle", f"--env.image_size={IMG}", "--env.episode_length=6"])
    res = compare_policies({"a": trained["folder"], "b": trained["folder"]}, env_cfg, 2, batch_size=2, seed=3,
                           out=tmp_path, progress=False)
    a, b = res["reports"]["a"], res["reports"]["b"]
    assert a["seeds"] == b["seeds"] == [3, 4] and a["rates"] == b["rates"]
    assert a["heat_at_first_intervention"] == b["heat_at_first_intervention"]
    table = (tmp_path / "comparison.md").read_text()
    assert "| a |" in table and "| b |" in table
    assert (tmp_path / "comparison_intervention_heat.png").is_file() and (tmp_path / "a" / "report.json").is_file()


def _lerobot_eval(folder, out, cwd):
    return subprocess.run(
        [cli("lerobot-eval"), f"--policy.path={folder}", "--env.type=thermal_unicycle", f"--env.image_size={IMG}",
         "--env.episode_length=10", "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, cwd=cwd, env=cli_env(),
    )


def test_stock_lerobot_eval_runs_the_hj_filter(trained, tmp_path):
    proc = _lerobot_eval(trained["folder"], tmp_path / "eval", tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 2


def test_stock_lerobot_eval_runs_a_least_restrictive_shield(trained, tmp_path):
    """The shield takes the HJ networks from the exported file or from the hj_filter folder (the same weights
    either way), and the stock lerobot-eval runs it."""
    from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
    from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy

    folder = trained["folder"]
    nominal = save_with_processors(UnicycleDemonstratorConfig(mode="goal", goal=[0.0, 0.0], device="cpu"),
                                   trained["dataset"], tmp_path / "park_on_plate")
    sources = {"exported_file": str(folder / "hj.safetensors"), "folder": str(folder)}
    shields = {name: SafetyShieldPolicy(SafetyShieldConfig(
        mode="least_restrictive", nominal_path=str(nominal), device="cpu", q_eps=0.0, hj_path=hj_path,
        world_model_path=str(folder / "world_model"))) for name, hj_path in sources.items()}
    weights = {name: shield.hj.networks.state_dict() for name, shield in shields.items()}
    assert weights["exported_file"].keys() == weights["folder"].keys()
    for key, value in weights["folder"].items():
        assert torch.equal(value, weights["exported_file"][key]), key
    shield_dir = tmp_path / "shield"
    shields["folder"].save_pretrained(shield_dir)
    proc = _lerobot_eval(shield_dir, tmp_path / "eval", tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 2
