"""End to end: the ``safety_rssm`` world model trained by the STOCK ``lerobot-train`` on a recorded Thermal
Unicycle dataset, evaluated from its checkpoints on the held-out validation episodes, then resumed.

The run uses the shipped CPU config ``configs/thermal_unicycle/rssm_mm_cpu.json`` with command-line
overrides that shrink it to test size (tiny widths, windows of 2 frames, 64 windows per batch: the hinge
loss's class means need many trajectories per batch to give a useful signal early in training).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO_ROOT, cli

pytestmark = pytest.mark.slow

EPISODES, IMAGE_SIZE, SEED = 150, 32, 3
STEPS, RESUME_STEPS, SAVE_FREQ = 120, 124, 20
CONFIG = REPO_ROOT / "configs" / "thermal_unicycle" / "rssm_mm_cpu.json"
TINY = [
    "--policy.cnn_depth=8", "--policy.cnn_multipliers=[1,2,4]", "--policy.mlp_layers=1", "--policy.mlp_units=64",
    "--policy.deter=64", "--policy.stoch=8", "--policy.hidden=64", "--policy.margin_units=32",
    "--policy.seq_len=2", "--policy.margin_scale=100", "--policy.optimizer_lr=1e-3", "--policy.margin_lr=1e-3",
    "--policy.val_fraction=0.2", "--policy.split_seed=0", "--batch_size=64", "--num_workers=2",
    f"--log_freq={SAVE_FREQ}", f"--save_freq={SAVE_FREQ}",
]


def _env() -> dict[str, str]:
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               OMP_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")
    # the plugin packages must be importable by lerobot-train even before an editable install
    extra = [str(REPO_ROOT), str(REPO_ROOT / "policies" / "lerobot_policy_safety"),
             str(REPO_ROOT / "policies" / "lerobot_env_safety")]
    env["PYTHONPATH"] = os.pathsep.join(extra + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _train(*args: str, timeout: int = 400) -> str:
    proc = subprocess.run([cli("lerobot-train"), *args], env=_env(), capture_output=True, text=True, timeout=timeout,
                          cwd=REPO_ROOT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"lerobot-train failed ({proc.returncode}):\n{out[-6000:]}"
    return out


def _logged(out: str, key: str) -> list[float]:
    """Values of ``key`` in lerobot-train's periodic metric lines, in order."""
    return [float(v) for v in re.findall(rf"\b{re.escape(key)}:(-?[0-9.]+)", out.replace("\r", "\n"))]


@pytest.fixture(scope="session")
def rssm_dataset(tmp_path_factory) -> Path:
    """Thermal Unicycle, 150 episodes of lossless 32x32 PNG frames (video codecs blur the 4-pixel vehicle
    and its IR brightness, i.e. the very heat cue the model must learn)."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("rssm_data") / "thermal_unicycle_32"
    return record_dataset(episodes=EPISODES, root=root, seed=SEED, image_size=IMAGE_SIZE, progress=False)


@pytest.fixture(scope="module")
def trained(rssm_dataset, tmp_path_factory) -> tuple[Path, str]:
    out_dir = tmp_path_factory.mktemp("rssm_run") / "run"
    log = _train(f"--config_path={CONFIG}", f"--dataset.root={rssm_dataset}",
                 f"--dataset.repo_id=local/{rssm_dataset.name}", f"--output_dir={out_dir}", f"--steps={STEPS}", *TINY)
    return out_dir, log


def _checkpoint(out_dir: Path, step: int) -> Path:
    return out_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"


def evaluate_on_val(model_dir: Path, dataset_root: Path) -> dict[str, float]:
    """Independent evaluation: cut every validation episode into consecutive seq_len windows, filter them with
    the checkpoint's RSSM and compare sign(l) with the labels over all real frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot_policy_safety.modeling_safety_rssm import SafetyRSSMPolicy

    policy = SafetyRSSMPolicy.from_pretrained(model_dir)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(model_dir))
    cfg = policy.config
    ds = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root, episodes=cfg.val_episodes)
    keys = [*cfg.input_keys, *cfg.target_keys, "action", cfg.failure_key]
    frames = ds.hf_dataset.with_format("torch")
    columns = {k: torch.stack(list(frames[k])) for k in dict.fromkeys(keys) if not k.startswith("observation.images")}
    images = {k: torch.stack([ds[i][k] for i in range(len(ds))]) for k in dict.fromkeys(keys) if k.startswith("observation.images")}
    episode = torch.as_tensor(np.asarray(ds.hf_dataset["episode_index"]))
    data = {**columns, **images}
    margins, labels, losses = [], [], []
    with torch.no_grad():
        for e in episode.unique():
            idx = (episode == e).nonzero()[:, 0]
            for start in range(0, len(idx) - cfg.seq_len + 1, cfg.seq_len):
                window = idx[start : start + cfg.seq_len]
                batch = pre({k: v[window][None] for k, v in data.items()})
                obs = policy.observations(batch)
                failure = batch[cfg.failure_key].reshape(1, -1)
                res = policy.model.loss(obs, batch["action"], failure, sample=False)
                margins.append(res.margin.reshape(-1))
                labels.append(failure.reshape(-1) > 0.5)
                losses.append(float(res.loss))
    margin, unsafe = torch.cat(margins), torch.cat(labels)
    tpr = float(((margin < 0) & unsafe).sum() / unsafe.sum())
    tnr = float(((margin >= 0) & ~unsafe).sum() / (~unsafe).sum())
    return {"loss": float(np.mean(losses)), "tpr": tpr, "tnr": tnr, "bal_acc": 0.5 * (tpr + tnr),
            "acc": float(((margin < 0) == unsafe).float().mean()), "unsafe_rate": float(unsafe.float().mean()),
            "n_unsafe": int(unsafe.sum()), "n": int(unsafe.numel())}


def test_stock_lerobot_train_learns_the_world_model_and_margin(trained, rssm_dataset):
    out_dir, log = trained
    final = _checkpoint(out_dir, STEPS)
    config = json.loads((final / "config.json").read_text())
    # the split is by trajectory, seeded, resolved once and saved with the checkpoint
    from lerobot_safety.data.splits import split_episodes

    expected_val = split_episodes(range(EPISODES), {"train": 0.8, "val": 0.2}, seed=0)["val"]
    assert config["val_episodes"] == expected_val
    # labels and privileged keys are never inputs; IR is an input of MM
    assert set(config["input_features"]) == {"observation.images.rgb", "observation.images.ir"}

    # the sequences and the label reached forward(): the metrics logged by the stock loop
    val_loss = _logged(log, "val_loss")
    assert len(val_loss) == STEPS // SAVE_FREQ and len(_logged(log, "margin_loss")) == STEPS // SAVE_FREQ
    assert val_loss[-1] < 0.5 * val_loss[0], f"validation loss did not decrease: {val_loss}"

    # independent evaluation of the checkpoints on the validation episodes
    early = evaluate_on_val(_checkpoint(out_dir, SAVE_FREQ), rssm_dataset)
    late = evaluate_on_val(final, rssm_dataset)
    print(f"\nvalidation after {SAVE_FREQ} steps: {early}\nvalidation after {STEPS} steps: {late}")
    assert late["n_unsafe"] >= 50 and late["n"] - late["n_unsafe"] >= 50, "precondition: both classes in validation"
    assert late["loss"] < early["loss"]
    # chance is 0.5 balanced accuracy; always predicting the majority class (safe) also scores 0.5
    assert late["bal_acc"] >= 0.6, late
    assert late["tpr"] > 0.3 and late["tnr"] > 0.3, late


def test_resume_continues_with_the_same_split_and_batches(trained, rssm_dataset):
    out_dir, _ = trained
    saved = json.loads((_checkpoint(out_dir, STEPS) / "config.json").read_text())
    log = _train(f"--config_path={_checkpoint(out_dir, STEPS) / 'train_config.json'}", "--resume=true",
                 f"--steps={RESUME_STEPS}", "--log_freq=2", "--save_freq=2", "--num_workers=0")
    assert "Resuming" in log or "resum" in log.lower()
    resumed = _checkpoint(out_dir, RESUME_STEPS)
    state = json.loads((resumed.parent / "training_state" / "training_step.json").read_text())
    assert state["step"] == RESUME_STEPS
    config = json.loads((resumed / "config.json").read_text())
    assert config["val_episodes"] == saved["val_episodes"] and config["seq_len"] == saved["seq_len"]
    # after resuming, training windows, labels and validation windows still reach forward()
    for key in ("recon_rgb", "recon_ir", "kl", "margin_loss", "val_loss", "val_margin_acc"):
        assert _logged(log, key), f"{key} missing from the resumed run's log"
    assert all(np.isfinite(_logged(log, "margin_loss")))
