"""End to end: the ``safety_rssm`` world model trained by the STOCK ``lerobot-train`` on a recorded Thermal
Unicycle dataset, evaluated from its checkpoints on the held-out validation episodes, then resumed.

The run uses the shipped CPU config ``thermal_unicycle/rssm_mm_cpu`` with command-line
overrides that shrink it to test size (tiny widths, windows of 2 frames, 64 windows per batch: the hinge
loss's class means need many trajectories per batch to give a useful signal early in training).
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO_ROOT, UNICYCLE_32_EPISODES, cli, cli_env

from lerobot_safety.reproduce.configs import config_path

pytestmark = pytest.mark.slow

EPISODES = UNICYCLE_32_EPISODES
STEPS, RESUME_STEPS, SAVE_FREQ = 120, 124, 20
CONFIG = config_path("thermal_unicycle/rssm_mm_cpu")
TINY = [
    "--policy.cnn_depth=8", "--policy.cnn_multipliers=[1,2,4]", "--policy.mlp_layers=1", "--policy.mlp_units=64",
    "--policy.deter=64", "--policy.stoch=8", "--policy.hidden=64", "--policy.margin_units=32",
    "--policy.seq_len=2", "--policy.margin_scale=100", "--policy.optimizer_lr=1e-3", "--policy.margin_lr=1e-3",
    "--policy.val_fraction=0.2", "--policy.split_seed=0", "--batch_size=64", "--num_workers=2",
    f"--log_freq={SAVE_FREQ}", f"--save_freq={SAVE_FREQ}",
]


def _train(*args: str, timeout: int = 400) -> str:
    proc = subprocess.run([cli("lerobot-train"), *args], env=cli_env(), capture_output=True, text=True, timeout=timeout,
                          check=False,
                          cwd=REPO_ROOT)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"lerobot-train failed ({proc.returncode}):\n{out[-6000:]}"
    return out


def _logged(out: str, key: str) -> list[float]:
    """Values of ``key`` in lerobot-train's periodic metric lines, in order."""
    return [float(v) for v in re.findall(rf"\b{re.escape(key)}:(-?[0-9.]+)", out.replace("\r", "\n"))]


@pytest.fixture(scope="module")
def trained(unicycle_32_dataset, tmp_path_factory) -> tuple[Path, str]:
    out_dir = tmp_path_factory.mktemp("rssm_run") / "run"
    log = _train(f"--config_path={CONFIG}", f"--dataset.root={unicycle_32_dataset}",
                 f"--dataset.repo_id=local/{unicycle_32_dataset.name}", f"--output_dir={out_dir}", f"--steps={STEPS}", *TINY)
    return out_dir, log


def _checkpoint(out_dir: Path, step: int) -> Path:
    return out_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"


def load_episodes(dataset_root: Path, episodes: list[int]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Every frame of ``episodes`` (images as float CxHxW in [0, 1]) and the episode index of each frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{dataset_root.name}", root=dataset_root, episodes=episodes)
    table = ds.hf_dataset.with_format("torch")
    keys = ["observation.images.rgb", "observation.images.ir", "observation.failure", "action"]
    data = {k: torch.stack(list(table[k])) for k in keys}
    for k in keys[:2]:  # the raw table holds uint8 images; lerobot-train divides by 255 the same way
        assert data[k].dtype == torch.uint8 and data[k].shape[1] == 3, (k, data[k].dtype, data[k].shape)
        data[k] = data[k].float() / 255.0
    return data, torch.as_tensor(np.asarray(ds.hf_dataset["episode_index"]))


def evaluate(model_dir: Path, data: dict[str, torch.Tensor], episode: torch.Tensor) -> dict[str, float]:
    """Independent evaluation: cut every episode into consecutive seq_len windows, filter them with the
    checkpoint's RSSM (after its saved preprocessor) and compare sign(l) with the labels on every frame."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_safety.policies.safety_rssm.modeling_safety_rssm import SafetyRSSMPolicy

    policy = SafetyRSSMPolicy.from_pretrained(model_dir)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(model_dir))
    cfg = policy.config
    windows = []
    for e in episode.unique():
        idx = (episode == e).nonzero()[:, 0]
        windows += [idx[s : s + cfg.seq_len] for s in range(0, len(idx) - cfg.seq_len + 1, cfg.seq_len)]
    windows = torch.stack(windows)  # [W, seq_len] frame indices, every window inside one episode
    batch = pre({k: v[windows] for k, v in data.items()})
    failure = batch[cfg.failure_key].reshape(windows.shape)
    with torch.no_grad():
        res = policy.model.loss(policy.observations(batch), batch["action"], failure, sample=False)
    margins, labels, losses = [res.margin.reshape(-1)], [failure.reshape(-1) > 0.5], [float(res.loss)]
    margin, unsafe = torch.cat(margins), torch.cat(labels)
    tpr = float(((margin < 0) & unsafe).sum() / unsafe.sum())
    tnr = float(((margin >= 0) & ~unsafe).sum() / (~unsafe).sum())
    return {"loss": float(np.mean(losses)), "tpr": tpr, "tnr": tnr, "bal_acc": 0.5 * (tpr + tnr),
            "acc": float(((margin < 0) == unsafe).float().mean()), "unsafe_rate": float(unsafe.float().mean()),
            "n_unsafe": int(unsafe.sum()), "n": int(unsafe.numel())}


def test_stock_lerobot_train_learns_the_world_model_and_margin(trained, unicycle_32_dataset):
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
    data, episode = load_episodes(unicycle_32_dataset, config["val_episodes"])
    early = evaluate(_checkpoint(out_dir, SAVE_FREQ), data, episode)
    late = evaluate(final, data, episode)
    print(f"\nvalidation after {SAVE_FREQ} steps: {early}\nvalidation after {STEPS} steps: {late}")
    assert late["n_unsafe"] >= 50 and late["n"] - late["n_unsafe"] >= 50, "precondition: both classes in validation"
    assert late["loss"] < early["loss"]
    # chance is 0.5 balanced accuracy; always predicting the majority class (safe, ~80% of the frames) also
    # scores 0.5. (This tiny run reached 0.72 in our runs; the threshold leaves room for seed / thread noise.)
    assert late["bal_acc"] >= 0.6, late
    assert late["tpr"] > 0.3 and late["tnr"] > 0.3, late


def test_resume_continues_with_the_same_split_and_batches(trained, unicycle_32_dataset):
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
