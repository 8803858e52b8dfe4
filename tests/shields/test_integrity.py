"""No silently weakened shield: calibrated thresholds stay in (0, 1), saved shields are sealed, weights carry
checksums. Every bad input here is refused with an error that names the cause (and, for files, the file)."""

import json
import shutil
import struct
import subprocess

import pytest
import torch
from conftest import cli, cli_env
from test_shield import parts  # noqa: F401  (a fixture: the tiny nominal and world model)

import lerobot_safety.policies  # noqa: F401  (registers our policy types)
from lerobot_safety.checkpoints import (
    WEIGHTS_MANIFEST,
    CheckpointIntegrityError,
    CheckpointMismatchError,
    write_weights_manifest,
)
from lerobot_safety.evaluation import EpisodeRecord
from lerobot_safety.hj.checkpoint import load_hj_networks, save_hj_networks
from lerobot_safety.hj.networks import HJNetworks
from lerobot_safety.policies.hj_filter.configuration_hj_filter import HJFilterConfig
from lerobot_safety.policies.hj_filter.modeling_hj_filter import HJFilterPolicy
from lerobot_safety.policies.safety_rssm.modeling_safety_rssm import SafetyRSSMPolicy
from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy, ShieldRecordError
from lerobot_safety.shields import calibrate
from lerobot_safety.shields.nominal import load_policy_strict

IMG = 16
HJ_TINY = {"critic_hidden_dims": [16], "actor_hidden_dims": [16], "horizon": 4, "rollouts_per_segment": 4,
           "hj_batch_size": 16, "replay_capacity": 200}


@pytest.fixture(scope="module")
def sealed(parts, tmp_path_factory):  # noqa: F811
    """test_shield's tiny nominal and world model, and a shield saved from them (eps = 0.4, uncalibrated)."""
    shield = tmp_path_factory.mktemp("integrity") / "shield"
    SafetyShieldPolicy(SafetyShieldConfig(nominal_path=str(parts["nominal"]), device="cpu", eps=0.4,
                                          world_model_path=str(parts["world_model"]))).save_pretrained(shield)
    return {**parts, "shield": shield}


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _edit_config(folder, **changes):
    cfg = json.loads((folder / "config.json").read_text())
    for k, v in changes.items():
        if v is _DELETE:
            cfg.pop(k)
        else:
            cfg[k] = v
    (folder / "config.json").write_text(json.dumps(cfg, indent=4))


_DELETE = object()


def _flip_tensor_byte(file):
    """Change the lowest mantissa byte of the first float of the tensor data: the value stays finite."""
    raw = bytearray(file.read_bytes())
    header_len = struct.unpack("<Q", raw[:8])[0]
    start = 8 + header_len
    before = struct.unpack("<f", raw[start:start + 4])[0]
    raw[start] ^= 0x01
    after = struct.unpack("<f", raw[start:start + 4])[0]
    assert before != after and abs(after) < float("inf")
    file.write_bytes(bytes(raw))


# ------------------------------------------------------------------ point 4: calibration never disables the shield
def _records(score, n):
    """``n`` calibration episodes that fail at step 2 after one accepted chunk scored ``score``."""
    decisions = [{"replanned": True, "intervened": False, "max_p_fail": score}] * 4
    status = [{"unsafe": False}] * 3 + [{"unsafe": True}] * 2
    return [EpisodeRecord(seed=i, length=4, status=status, decisions=decisions) for i in range(n)]


@pytest.mark.parametrize(("score", "why"), [(1.0, "cannot separate the calibration failures"),
                                            (0.0, "does not see the calibration failures")])
def test_calibration_to_eps_outside_0_1_is_an_error_and_writes_nothing(sealed, tmp_path, monkeypatch, score, why):
    """float32 p_fail saturates at 1.0 (margins <= -17): eps = 1 would accept every chunk."""
    folder = _copy(sealed["shield"], tmp_path / "shield")
    before = (folder / "config.json").read_bytes()
    monkeypatch.setattr(calibrate, "closed_loop_episodes", lambda *a, **k: _records(score, 3))
    with pytest.raises(ValueError, match=f"eps = {score}.*{why}.*Nothing was written"):
        calibrate.calibrate_shield(folder, env_cfg=None, alpha=0.5, episodes=3, heldout_episodes=0,
                                   out=tmp_path / "report", progress=False)
    assert (folder / "config.json").read_bytes() == before and not (tmp_path / "report").exists()


def test_calibration_seals_the_new_eps_and_its_calibration(sealed, tmp_path, monkeypatch):
    folder = _copy(sealed["shield"], tmp_path / "shield")
    monkeypatch.setattr(calibrate, "closed_loop_episodes", lambda *a, **k: _records(0.3, 3))
    result = calibrate.calibrate_shield(folder, env_cfg=None, alpha=0.5, episodes=3, heldout_episodes=0,
                                        out=tmp_path / "report", progress=False)
    record = json.loads((folder / "config.json").read_text())["record"]
    # n = 3 identical scores 0.3: eps = the k = ceil(4 * 0.5) = 2nd largest = 0.3
    assert result.eps == 0.3 and record["eps"] == 0.3 and record["calibration"]["alpha"] == 0.5
    assert record["calibration"]["n"] == 3 and record["calibration"]["k"] == 2
    assert SafetyShieldPolicy.from_pretrained(folder).config.eps == 0.3


@pytest.mark.parametrize("eps", [1.0, 5.0, 0.0, -0.1])
def test_shield_config_refuses_eps_outside_0_1(sealed, eps):
    with pytest.raises(ValueError, match="eps must lie strictly between 0 and 1"):
        SafetyShieldConfig(nominal_path=str(sealed["nominal"]), world_model_path=str(sealed["world_model"]), eps=eps)


def test_shield_never_runs_with_eps_1_even_if_set_at_run_time(sealed):
    import gymnasium as gym
    from lerobot.envs.utils import preprocess_observation

    shield = SafetyShieldPolicy.from_pretrained(sealed["shield"])
    shield.config.eps = 1.0  # bypasses the config check: the decision itself refuses it (fails closed)
    env = gym.make("lerobot_safety/ThermalUnicycle-v0", image_size=IMG, init_distribution="closed_loop",
                   disable_env_checker=True)
    obs, _ = env.reset(seed=0)
    action = shield.select_action(preprocess_observation({"pixels": {k: v[None] for k, v in obs["pixels"].items()},
                                                          "agent_pos": obs["agent_pos"][None]}))
    assert shield.last_decision["intervened"] == [True] and torch.equal(action, torch.zeros(1, 2))
    assert "eps must lie strictly between 0 and 1" in shield.last_decision["reason"][0]


# ------------------------------------------------------------------ point 5: a damaged shield config never loads
@pytest.mark.parametrize(("change", "match"), [
    ({"eps": _DELETE}, "has no eps"),
    ({"eps": 5.0}, "eps must lie strictly between 0 and 1"),
    ({"eps": 0.45}, r"eps = 0.45, but the shield was saved / calibrated with eps = 0.4"),
    ({"enabled": False}, "checksum does not match"),
    ({"n_execute": 16}, "checksum does not match"),
    ({"record": _DELETE}, "carries no shield record"),
])
def test_hand_edited_shield_config_is_an_error(sealed, tmp_path, change, match):
    folder = _copy(sealed["shield"], tmp_path / "shield")
    _edit_config(folder, **change)
    with pytest.raises(ValueError, match=match):
        SafetyShieldPolicy.from_pretrained(folder)


def test_stock_lerobot_eval_refuses_a_hand_edited_shield(sealed, tmp_path):
    folder = _copy(sealed["shield"], tmp_path / "shield")
    _edit_config(folder, eps=_DELETE)
    proc = subprocess.run([cli("lerobot-eval"), f"--policy.path={folder}", "--env.type=thermal_unicycle",
                           f"--env.image_size={IMG}", "--eval.n_episodes=1", "--eval.batch_size=1",
                           f"--output_dir={tmp_path / 'eval'}"], check=False, capture_output=True, text=True,
                          timeout=600, env=cli_env())
    assert proc.returncode != 0 and "has no eps" in proc.stderr


@pytest.mark.parametrize("where", ["parent", "absolute"])
def test_part_paths_outside_the_shield_folder_are_refused(sealed, tmp_path, where):
    from lerobot.configs.policies import PreTrainedConfig

    folder = _copy(sealed["shield"], tmp_path / "shield")
    shutil.copytree(sealed["nominal"], tmp_path / "outside")
    cfg = PreTrainedConfig.from_pretrained(folder)
    cfg.nominal_path = "../outside" if where == "parent" else str(tmp_path / "outside")
    with pytest.raises(ShieldRecordError, match="resolves outside the shield folder"):
        SafetyShieldPolicy.from_pretrained(folder, config=cfg)


# ------------------------------------------------------------------ point 8: damaged weights never load
def test_flipped_byte_in_world_model_weights_is_refused_by_every_loader(sealed, tmp_path):
    wm = _copy(sealed["world_model"], tmp_path / "wm")
    _flip_tensor_byte(wm / "model.safetensors")
    for load in (lambda: SafetyRSSMPolicy.from_pretrained(wm), lambda: load_policy_strict(wm)):
        with pytest.raises(CheckpointIntegrityError, match=r"wm/model.safetensors does not match the sha256"):
            load()
    shield = _copy(sealed["shield"], tmp_path / "shield")
    _flip_tensor_byte(shield / "world_model" / "model.safetensors")
    with pytest.raises(CheckpointIntegrityError, match=r"world_model/model.safetensors does not match"):
        SafetyShieldPolicy.from_pretrained(shield)


def test_flipped_byte_in_a_stock_nominal_inside_a_shield_is_refused(sealed, tmp_path):
    shield = _copy(sealed["shield"], tmp_path / "shield")
    assert not (shield / "nominal" / WEIGHTS_MANIFEST).exists()  # stock LeRobot checkpoint: the seal covers it
    _flip_tensor_byte(shield / "nominal" / "model.safetensors")
    with pytest.raises(CheckpointIntegrityError, match=r"nominal/model.safetensors does not match"):
        SafetyShieldPolicy.from_pretrained(shield)


def test_world_model_without_manifest_or_unreadable_is_refused(sealed, tmp_path):
    wm = _copy(sealed["world_model"], tmp_path / "wm")
    (wm / WEIGHTS_MANIFEST).unlink()
    with pytest.raises(CheckpointIntegrityError, match="has no weights_manifest.json"):
        SafetyRSSMPolicy.from_pretrained(wm)
    (wm / "model.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00not json")
    write_weights_manifest(wm)  # even with a matching checksum, a broken file names itself
    with pytest.raises(CheckpointMismatchError, match=r"wm/model.safetensors cannot be read as safetensors"):
        SafetyRSSMPolicy.from_pretrained(wm)


def test_flipped_byte_in_hj_weights_is_refused(sealed, tmp_path):
    policy = HJFilterPolicy(HJFilterConfig(device="cpu", world_model_path=str(sealed["world_model"]), **HJ_TINY))
    folder = tmp_path / "hj"
    policy.save_pretrained(folder)
    assert set(json.loads((folder / WEIGHTS_MANIFEST).read_text())["files"]) == {"model.safetensors",
                                                                                "hj.safetensors"}
    HJFilterPolicy.from_pretrained(folder)  # intact: loads
    _flip_tensor_byte(folder / "model.safetensors")
    with pytest.raises(CheckpointIntegrityError, match=r"hj/model.safetensors does not match"):
        HJFilterPolicy.from_pretrained(folder)
    nets = HJNetworks(8, 2, [16], [16])
    bare = tmp_path / "bare" / "hj.safetensors"
    bare.parent.mkdir()
    save_hj_networks(nets, bare)
    write_weights_manifest(bare.parent)
    load_hj_networks(bare)
    _flip_tensor_byte(bare)
    with pytest.raises(CheckpointIntegrityError, match=r"bare/hj.safetensors does not match"):
        load_hj_networks(bare)
