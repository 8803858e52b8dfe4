"""The stock LeRobot CLIs discover our plugin types; the lerobot-safety CLI records and pushes safely."""

import json
import os
import re
import subprocess
import sys

import pytest
from conftest import REPO_ROOT, cli
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig


def _our_choices(registry) -> set[str]:
    import lerobot_env_safety  # noqa: F401

    import lerobot_safety.policies  # noqa: F401  (registers our policy types)

    return {
        name for name, cls in registry.get_known_choices().items()
        if cls.__module__.startswith(("lerobot_policy_safety", "lerobot_safety", "lerobot_env_safety"))
    }


def _choices_in_help(text: str, flag: str) -> set[str]:
    match = re.search(re.escape(flag) + r" \{([^}]*)\}", text)
    assert match, f"{flag} not found in --help output"
    return set(match.group(1).split(","))


@pytest.mark.parametrize("script", ["lerobot-train", "lerobot-eval"])
def test_stock_cli_discovers_every_policy_and_env_type(script):
    policies, envs = _our_choices(PreTrainedConfig), _our_choices(EnvConfig)
    assert "unicycle_demonstrator" in policies and "thermal_unicycle" in envs
    out = subprocess.run([cli(script), "--help"], capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert policies <= _choices_in_help(out.stdout, "--policy.type")
    assert envs <= _choices_in_help(out.stdout, "--env.type")


def test_stock_lerobot_eval_runs_the_demonstrator_in_thermal_unicycle(tmp_path):
    out_dir = tmp_path / "eval"
    cmd = [
        cli("lerobot-eval"), "--policy.type=unicycle_demonstrator", "--policy.goal=[0,0]", "--policy.device=cpu",
        "--env.type=thermal_unicycle", "--env.image_size=32", "--env.episode_length=200",
        "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=true",
        f"--output_dir={out_dir}", "--seed=3",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((out_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    # The nominal parks on the hot plate. Starting inside at heat >= 0.55, 200 steps inside heat it by up
    # to 0.0015 * 200 = 0.3 > 0.8 - 0.55: every episode overheats, so none is a success.
    assert overall["pc_success"] == 0.0


def _run_cli(*args, env=None):
    return subprocess.run([cli("lerobot-safety"), *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, **(env or {})})


def test_record_cli_refuses_existing_root_and_prints_summary(tmp_path):
    root = tmp_path / "ds"
    ok = _run_cli("record", "--env", "thermal_unicycle", "--episodes", "2", "--root", str(root), "--seed", "1",
                  "--image-size", "16")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "2 episodes" in ok.stdout and "observation.failure" in ok.stdout
    again = _run_cli("record", "--episodes", "2", "--root", str(root), "--image-size", "16")
    assert again.returncode == 2 and "--overwrite" in again.stderr
    bad = _run_cli("record", "--env", "moon_lander", "--episodes", "1", "--root", str(tmp_path / "x"))
    assert bad.returncode == 2 and "unknown env" in bad.stderr and not (tmp_path / "x").exists()


def test_dataset_card_and_push_plan(tiny_unicycle_dataset):
    from lerobot_safety.data.hub import render_dataset_card, upload_plan

    card = render_dataset_card(tiny_unicycle_dataset, "me/thermal-unicycle")
    assert "$" not in card.replace("$$", "")  # every placeholder filled
    assert card.startswith("---\nlicense: apache-2.0")
    assert "me/thermal-unicycle" in card and "| episodes | 8 |" in card
    for key in ("observation.images.rgb", "observation.images.ir", "observation.failure", "observation.environment_state"):
        assert f"`{key}`" in card
    assert "h > 0.8" in card and "--seed 7" in card
    plan = upload_plan(tiny_unicycle_dataset, "me/thermal-unicycle")
    paths = [p for p, _ in plan.files]
    assert "meta/info.json" in paths and any(p.startswith("data/") for p in paths)
    assert not any(p.startswith("images/") for p in paths)
    dry = _run_cli("push", "--root", str(tiny_unicycle_dataset), "--repo-id", "me/thermal-unicycle", "--dry-run")
    assert dry.returncode == 0 and "meta/info.json" in dry.stdout and "README.md" in dry.stdout


def _snapshot(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_push_without_token_or_network_fails_clearly_and_keeps_the_dataset(tiny_unicycle_dataset, tmp_path):
    before = _snapshot(tiny_unicycle_dataset)
    no_token = _run_cli("push", "--root", str(tiny_unicycle_dataset), "--repo-id", "me/x",
                        env={"HF_TOKEN": "", "HF_HOME": str(tmp_path / "hf_home")})
    assert no_token.returncode == 2 and "no Hugging Face token" in no_token.stderr
    secret = "hf_" + "Zq" * 17
    offline = _run_cli("push", "--root", str(tiny_unicycle_dataset), "--repo-id", "me/x",
                       env={"HF_TOKEN": secret, "HF_HOME": str(tmp_path / "hf_home"), "HF_HUB_OFFLINE": "1"})
    assert offline.returncode == 2 and "local dataset is intact" in offline.stderr
    assert secret not in offline.stderr + offline.stdout + no_token.stderr
    assert _snapshot(tiny_unicycle_dataset) == before


def test_python_api_is_importable_without_side_effects():
    proc = subprocess.run([sys.executable, "-c", "import lerobot_safety, gymnasium as g; "
                           "print('lerobot_safety/ThermalUnicycle-v0' in g.registry)"],
                          capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "True"
