"""Run the stock ``lerobot-train`` in a process of its own (the code path a user runs), with a progress bar."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from lerobot_safety.reproduce.launcher import current as current_launcher
from lerobot_safety.reproduce.launcher import stage_env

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


def _console_script(name: str) -> str:
    exe = Path(sys.executable).parent / name
    return str(exe) if exe.exists() else name


def visible_gpus() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def train_command(config_path: str | Path, output_dir: str | Path, overrides: dict[str, Any], steps: int,
                  gpus: int | None = None) -> list[str]:
    """The ``lerobot-train`` command line; on a CUDA run with several visible GPUs (``gpus``, default: what
    torch sees) it goes through ``accelerate launch --multi_gpu`` (LeRobot's multi-GPU path, one process per
    GPU; ``batch_size`` is then per GPU)."""
    cmd = [_console_script("lerobot-train"), f"--config_path={config_path}", f"--output_dir={output_dir}",
           cli_arg("steps", steps)]
    cmd += [cli_arg(k, v) for k, v in overrides.items()]
    if not str(overrides.get("policy.device", "")).startswith("cuda"):
        return cmd
    gpus = visible_gpus() if gpus is None else gpus
    if gpus > 1:
        cmd = [_console_script("accelerate"), "launch", "--multi_gpu", f"--num_processes={gpus}", *cmd]
    return cmd


def entry_point(script: str) -> str | None:
    """The ``module:function`` an installed console script runs (``lerobot-train``: LeRobot's own entry point)."""
    from importlib.metadata import entry_points

    found = entry_points(group="console_scripts", name=script)
    return next(iter(found)).value if found else None


@contextmanager
def _started(cmd: list[str]) -> Iterator[tuple[Iterable[str], Callable[[], int], str]]:
    """``cmd`` started in :func:`~lerobot_safety.reproduce.launcher.stage_env`: its output lines (stdout and
    stderr), a function that waits for its exit status, and how it started (``"subprocess"`` or ``"fork"``).
    A plain ``lerobot-train`` command forks from the running launcher when there is one (LeRobot's entry point
    with the same ``sys.argv``, without importing LeRobot again); anything else (``accelerate launch``) is a
    subprocess."""
    env = stage_env()
    target = entry_point("lerobot-train") if cmd[0] == _console_script("lerobot-train") else None
    launcher = current_launcher(env) if target else None
    if launcher is None:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        assert proc.stdout is not None
        with proc.stdout:
            yield proc.stdout, proc.wait, "subprocess"
        return
    read_fd, write_fd = os.pipe()
    try:
        child = launcher.start(target, ["lerobot-train", *cmd[1:]], stdout=write_fd, stderr=write_fd, env=env)
    finally:
        os.close(write_fd)  # the child holds its own copy: the output ends when the child does
    with open(read_fd, encoding="utf-8", errors="replace") as output:
        yield output, lambda: launcher.wait(child), "fork"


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
    cmd = train_command(config_path, output_dir, overrides, steps)
    log_file = output_dir.parent / f"{output_dir.name}.log"
    last_metrics: dict[str, float] = {}
    tail: list[str] = []
    with open(log_file, "w") as log, tqdm(total=steps, desc=desc, unit="step", disable=not progress) as bar, \
            _started(cmd) as (lines, wait_exit, how):
        log.write(" ".join(cmd) + "\n")
        log.write("# started by forking the stage launcher\n" if how == "fork" else "# started as a fresh process\n")
        for line in lines:
            log.write(line)
            tail = (tail + [line])[-40:]
            match = _STEP.search(line)
            if match and "loss:" in line:
                done = int(float(match.group(1)) * _SCALE[match.group(2)])
                bar.update(max(0, min(done, steps) - bar.n))
                last_metrics = parse_log_metrics(line)
                bar.set_postfix(loss=last_metrics.get("loss"))
        code = wait_exit()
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


def policy_for_image_size(config: str | Path, size: int) -> dict[str, Any]:
    """The policy fields of a shipped ``lerobot-train`` config that follow a run's image size: ``image_size``
    (policy types that have it) and the height / width of the ``VISUAL`` input features the config declares
    (e.g. LeRobot's diffusion policy)."""
    from dataclasses import fields

    import lerobot.policies  # noqa: F401  (registers LeRobot's policy types)
    from lerobot.configs import PreTrainedConfig

    import lerobot_safety.policies  # noqa: F401  (registers our policy types)

    policy = json.loads(Path(config).read_text())["policy"]
    updates: dict[str, Any] = {}
    if "image_size" in {f.name for f in fields(PreTrainedConfig.get_choice_class(policy["type"]))}:
        updates["image_size"] = size
    features = policy.get("input_features")
    if features:
        updates["input_features"] = {
            key: {**ft, "shape": [ft["shape"][0], size, size]} if ft["type"] == "VISUAL" else ft
            for key, ft in features.items()}
    return updates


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
