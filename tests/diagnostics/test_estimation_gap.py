"""The method's estimation-gap findings on Thermal Unicycle, with CPU-profile world models.

The shipped CPU configs ``rssm_rgb_cpu.json`` (RGB -> RGB) and ``rssm_mm_cpu.json`` (RGB+IR -> RGB+IR) are
trained side by side by the STOCK ``lerobot-train`` on the same 32 px dataset (fewer steps than the study,
the configs' sizes otherwise), then diagnosed on a second, independently recorded dataset (120 trajectories
from another seed, which neither model saw; the probe's 80/10/10 trajectory split needs many of them):

* the observability probe (``I/H(Y)`` of a calibrated linear probe) of the RGB-only model's encoder is
  below that of the MM model's IR branch: one RGB frame says nothing about heat (the env renders RGB
  independently of it, except the charred look after a failure outside the disk), one IR frame shows it.
  At these 300 training steps the RGB encoder still picks up some of the label (the charred look, where
  unsafe frames lie), and how much depends on the training run: the bounds below leave room for the
  spread over ``lerobot-train`` seeds that the README reports;
* 16-step open-loop safety predictions of the MM model beat the RGB-only model's (F1 with either class as
  the positive one).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from conftest import REPO_ROOT, cli, cli_env

pytestmark = pytest.mark.slow

from lerobot_safety.reproduce.studies.thermal_unicycle.study import CONFIGS  # noqa: E402

STEPS = 300
HELDOUT_EPISODES, HELDOUT_SEED, PROBE_SEEDS = 120, 101, range(2)  # the cross-fitted probe scores every episode


@pytest.fixture(scope="module")
def unseen_dataset(tmp_path_factory) -> Path:
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("estimation_gap_data") / "thermal_unicycle_32_unseen"
    return record_dataset(episodes=HELDOUT_EPISODES, root=root, seed=HELDOUT_SEED, image_size=32, progress=False)


@pytest.fixture(scope="module")
def world_models(unicycle_32_dataset, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("estimation_gap")
    procs = {}
    for variant in ("rgb", "mm"):
        log = open(out / f"{variant}.log", "w")  # noqa: SIM115 - closed below, after the process ends
        cmd = [cli("lerobot-train"), f"--config_path={CONFIGS / f'rssm_{variant}_cpu.json'}",
               f"--dataset.root={unicycle_32_dataset}", f"--dataset.repo_id=local/{unicycle_32_dataset.name}",
               f"--output_dir={out / variant}", f"--steps={STEPS}", f"--save_freq={STEPS}", "--log_freq=50",
               "--num_workers=0"]
        procs[variant] = (subprocess.Popen(cmd, env=cli_env(), stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT), log)
    models = {}
    for variant, (proc, log) in procs.items():
        code = proc.wait(timeout=900)
        log.close()
        text = (out / f"{variant}.log").read_text()
        assert code == 0, f"lerobot-train {variant} failed ({code}):\n{text[-6000:]}"
        models[variant] = out / variant / "checkpoints" / "last" / "pretrained_model"
    return models


def _row(result: dict, modality: str) -> dict:
    (row,) = [r for r in result["rows"] if r["modality"] == modality]
    return row


def test_rgb_encoder_knows_less_about_heat_than_the_ir_encoder(world_models, unseen_dataset, tmp_path):
    from lerobot_safety.diagnostics.pipeline import diagnose_observability, load_world_model

    rgb = load_world_model(world_models["rgb"], name="RGB")
    mm = load_world_model(world_models["mm"], name="MM")
    episodes = list(range(HELDOUT_EPISODES))
    seeds = PROBE_SEEDS
    res_rgb = diagnose_observability(unseen_dataset, tmp_path / "rgb", rgb, episodes=episodes, seeds=seeds,
                                     progress=False)
    res_mm = diagnose_observability(unseen_dataset, tmp_path / "mm", mm, episodes=episodes, seeds=seeds,
                                    progress=False)
    assert res_rgb["episodes"] == res_mm["episodes"] == episodes
    assert [r["modality"] for r in res_rgb["rows"]] == ["rgb"]
    assert {r["modality"] for r in res_mm["rows"]} == {"rgb", "ir", "rgb+ir"}
    mi_rgb = _row(res_rgb, "rgb")["mi_normalized_median"]
    mi_ir = _row(res_mm, "ir")["mi_normalized_median"]
    mi_mm = _row(res_mm, "rgb+ir")["mi_normalized_median"]
    print(f"\nI/H(Y) median over {len(seeds)} probe splits: RGB model rgb {mi_rgb:.3f}; "
          f"MM model ir {mi_ir:.3f}, rgb+ir {mi_mm:.3f}")
    # the cross-fitted bound is clipped at the label prior (0)
    assert mi_ir > 0.3, "the MM model's IR encoder should carry much of the safety information"
    assert mi_ir > mi_rgb + 0.1, (mi_rgb, mi_ir)
    assert mi_mm > mi_rgb + 0.1, (mi_rgb, mi_mm)


def test_mm_open_loop_predictions_beat_rgb_only(world_models, unseen_dataset, tmp_path):
    from lerobot_safety.diagnostics.pipeline import diagnose_rollout, load_world_model

    models = [load_world_model(world_models["mm"], name="MM"), load_world_model(world_models["rgb"], name="RGB")]
    res = diagnose_rollout(unseen_dataset, models, tmp_path, history=3, horizon=16, max_windows=1500,
                           episodes=list(range(HELDOUT_EPISODES)), progress=False)
    mm, rgb = res["models"]["MM"]["open_loop"], res["models"]["RGB"]["open_loop"]
    print("\nopen loop, 16 steps:", json.dumps({"MM": mm, "RGB": rgb}, indent=1))
    assert res["n_windows"] > 500
    assert abs(mm["ts"] + mm["fs"] + mm["fu"] + mm["tu"] - 1) < 1e-6
    # safe frames dominate, so the unsafe class is where IR shows: staying in the disk looks the same in RGB
    # whether the vehicle is hot or not
    assert mm["f1"] > rgb["f1"], (mm, rgb)
    assert mm["f1_unsafe"] > rgb["f1_unsafe"] + 0.1, (mm, rgb)
    assert (Path(tmp_path) / "rollout.md").is_file()
