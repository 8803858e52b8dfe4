"""Run the stock ``lerobot-train`` in a subprocess (the code path a user runs), with a progress bar."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

_STEP = re.compile(r"\bstep:(\d+(?:\.\d+)?)([KMB]?)\b")
_METRIC = re.compile(r"\b([a-z_]+):(-?\d+(?:\.\d+)?(?:e[-+]?\d+)?)\b")
_SCALE = {"": 1, "K": 1_000, "M": 1_000_000, "B": 1_000_000_000}


def cli_arg(key: str, value: Any) -> str:
    """``--key=value`` in the syntax draccus parses (lists as ``[a,b]``, booleans lower-case, None null)."""
    if isinstance(value, bool):
        value = str(value).lower()
    elif value is None:
        value = "null"
    elif isinstance(value, list | tuple):
        value = "[" + ",".join(str(v) for v in value) + "]"
    return f"--{key}={value}"


def parse_log_metrics(line: str) -> dict[str, float]:
    return {k: float(v) for k, v in _METRIC.findall(line) if k not in ("step", "smpl", "ep", "epch")}


def lerobot_train(
    config_path: str | Path,
    output_dir: str | Path,
    overrides: dict[str, Any],
    steps: int,
    desc: str = "lerobot-train",
    progress: bool = True,
) -> tuple[Path, dict[str, float]]:
    """Train with ``lerobot-train --config_path=... --output_dir=...`` and return the last checkpoint.

    Returns ``(pretrained_model folder, metrics of the last logged step)``; the full log is kept in
    ``output_dir.parent / (output_dir.name + ".log")``. Raises with the log's tail if training fails.
    """
    output_dir = Path(output_dir)
    if output_dir.exists():
        shutil.rmtree(output_dir)  # lerobot-train refuses an existing output_dir unless resuming
    exe = Path(sys.executable).parent / "lerobot-train"
    cmd = [str(exe if exe.exists() else "lerobot-train"), f"--config_path={config_path}",
           f"--output_dir={output_dir}", cli_arg("steps", steps)]
    cmd += [cli_arg(k, v) for k, v in overrides.items()]
    log_file = output_dir.parent / f"{output_dir.name}.log"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
    # Torch uses every core by default; with data-loader workers beside it that oversubscribes small
    # machines badly (measured 2x slower updates on 2 cores). A user's own setting wins.
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 2) // 2)))
    last_metrics: dict[str, float] = {}
    tail: list[str] = []
    with open(log_file, "w") as log, tqdm(total=steps, desc=desc, unit="step", disable=not progress) as bar:
        log.write(" ".join(cmd) + "\n")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        assert proc.stdout is not None
        for line in proc.stdout:
            log.write(line)
            tail = (tail + [line])[-40:]
            match = _STEP.search(line)
            if match and "loss:" in line:
                done = int(float(match.group(1)) * _SCALE[match.group(2)])
                bar.update(max(0, min(done, steps) - bar.n))
                last_metrics = parse_log_metrics(line)
                bar.set_postfix(loss=last_metrics.get("loss"))
        code = proc.wait()
        bar.update(steps - bar.n) if code == 0 else None
    if code != 0:
        raise RuntimeError(f"lerobot-train failed (exit {code}); log {log_file}:\n{''.join(tail)}")
    model = output_dir / "checkpoints" / "last" / "pretrained_model"
    if not (model / "config.json").is_file():
        raise RuntimeError(f"lerobot-train finished but wrote no checkpoint at {model}; see {log_file}")
    return model, last_metrics


def config_for_dataset(config: str | Path, dataset: Path, out: Path, policy: dict[str, Any] | None = None) -> Path:
    """A copy of a ready ``lerobot-train`` config at ``out`` pointing at the local ``dataset``, with the raw
    ``policy`` fields in ``policy`` replaced (draccus reads nested dicts)."""
    raw = json.loads(Path(config).read_text())
    raw.setdefault("dataset", {}).update({"repo_id": f"local/{dataset.name}", "root": str(dataset)})
    raw["policy"].update(policy or {})
    out.write_text(json.dumps(raw, indent=2))
    return out


def train_into(tmp: Path, config: str | Path, dataset: Path, steps: int, overrides: dict[str, Any], *,
               desc: str, progress: bool = True, policy: dict[str, Any] | None = None) -> dict[str, float]:
    """A pipeline stage's training: ``lerobot-train`` from ``config`` on ``dataset`` into ``tmp/model``.

    The config copy is kept as ``tmp/train_config.json`` and the log as ``tmp/train.log``; optimiser state and
    intermediate checkpoints are not kept. Returns the metrics of the last logged step.
    """
    cfg = config_for_dataset(config, dataset, tmp / "train_config.json", policy)
    model, metrics = lerobot_train(cfg, tmp / "train", overrides, steps, desc=desc, progress=progress)
    shutil.copytree(model, tmp / "model")
    shutil.rmtree(tmp / "train")
    return metrics


def policy_for_image_size(config: str | Path, size: int) -> dict[str, Any]:
    """``{"image_size": size}`` if the policy type of the shipped ``config`` has that field, else ``{}``."""
    from dataclasses import fields

    import lerobot.policies  # noqa: F401  (registers LeRobot's policy types)
    from lerobot.configs import PreTrainedConfig

    import lerobot_safety.policies  # noqa: F401  (registers our policy types)

    policy_type = json.loads(Path(config).read_text())["policy"]["type"]
    return {"image_size": size} if "image_size" in {f.name for f in fields(PreTrainedConfig.get_choice_class(policy_type))} \
        else {}
