"""Record safety datasets from our simulated environments (``lerobot-safety record``)."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from lerobot_safety.data import durability
from lerobot_safety.data.schema import ENV_STATE_KEY, FAILURE_KEY
from lerobot_safety.data.writer import SafetyDatasetWriter
from lerobot_safety.registry import get_env

logger = logging.getLogger(__name__)


def episode_seed(seed: int, episode_index: int) -> int:
    """Seed of one episode: independent streams per episode, so ``--resume`` continues identically."""
    return int(np.random.SeedSequence([seed, episode_index]).generate_state(1)[0])


RECORDING_FILE = "meta/safety_recording.json"
# What makes the episodes of a recording: a resume must use exactly these (the episode count may grow).
RECORDING_SETTINGS = ("env", "seed", "image_size", "max_steps", "policy", "options", "use_videos")


def check_resume_settings(root: Path, settings: dict) -> None:
    """Raise unless ``settings`` are those the recording at ``root`` was started with (naming each difference)."""
    path = root / RECORDING_FILE
    if not path.is_file():
        raise ValueError(f"cannot resume {root}: {path} is missing, so its recording settings are unknown")
    stored = json.loads(path.read_text())
    differ = [f"{k}: recorded with {stored.get(k)!r}, asked for {settings[k]!r}" for k in RECORDING_SETTINGS
              if _json_value(stored.get(k)) != _json_value(settings[k])]
    if differ:
        raise ValueError(f"cannot resume {root} with other settings than it was recorded with ({'; '.join(differ)}); "
                         "resume with the recorded settings, or record into a new --root")


def _json_value(value):
    return json.loads(json.dumps(value))


def record_dataset(
    env: str = "thermal_unicycle",
    episodes: int = 50,
    root: str | Path = "outputs/datasets/thermal_unicycle",
    seed: int = 0,
    repo_id: str | None = None,
    image_size: int | None = None,
    max_steps: int | None = None,
    policy: str | None = None,
    options: dict[str, Any] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    use_videos: bool = False,
    progress: bool = True,
    after_episode: Callable[[int], None] | None = None,
) -> Path:
    """Record ``episodes`` episodes of a registered env (with ``resume``: until the dataset holds that many).

    ``policy`` names one of the env's demonstrators (:attr:`EnvSpec.demonstrators`, default
    :attr:`EnvSpec.default_demonstrator`; for the Thermal Unicycle ``random`` is the paper's data, ``goal``
    teleop-like goal-directed driving, ``stay``), built per episode with ``options`` (e.g. ``{"goal": (0, 0)}``:
    park on the hot plate). Episodes start from the env's data-collection distribution and last at most
    ``max_steps`` frames (default :attr:`EnvSpec.default_max_steps`) or until the env ends them.
    ``after_episode(i)`` is called after episode ``i`` is saved (used by tests to simulate an interruption).
    """
    spec = get_env(env)
    policy = policy or spec.default_demonstrator
    options = dict(options or {})
    image_size = image_size or spec.default_image_size
    max_steps = max_steps or spec.default_max_steps
    if policy not in spec.demonstrators:
        raise ValueError(f"unknown policy {policy!r} for env {env!r}; choose one of {sorted(spec.demonstrators)}")
    if episodes < 1 or max_steps < 1:
        raise ValueError("episodes and max_steps must be >= 1")
    if progress:  # one bar for the recording, not one per saved episode from `datasets`
        import datasets

        datasets.disable_progress_bars()
    root = Path(root)
    repo_id = repo_id or f"local/{root.name}"
    settings = {"env": env, "seed": seed, "image_size": image_size, "max_steps": max_steps, "policy": policy,
                "options": options, "use_videos": use_videos}
    if resume and (root / "meta" / "info.json").is_file():  # (anything else: the writer says what is wrong)
        check_resume_settings(root, settings)
    gym_env = spec.make_env(image_size, max_steps)
    if resume:
        writer = SafetyDatasetWriter.resume(root, repo_id)
        if writer.image_shapes.get(spec.modalities[0], (None,))[0] != image_size:
            writer.close()
            raise ValueError(f"cannot resume {root}: it stores images of shape {writer.image_shapes}")
    else:
        writer = SafetyDatasetWriter.create(
            root=root,
            repo_id=repo_id,
            fps=spec.fps,
            image_shapes={m: (image_size, image_size) for m in spec.modalities},
            state_names=spec.state_names,
            action_names=spec.action_names,
            env_state_names=spec.env_state_names,
            robot_type=spec.robot_type,
            use_videos=use_videos,
            overwrite=overwrite,
        )
        durability.write_json_atomically(root / RECORDING_FILE, {**settings, "episodes": episodes, "complete": False})
    with writer:
        start = writer.num_episodes
        bar = tqdm(range(start, episodes), desc=f"recording {env}", unit="ep", disable=not progress,
                   initial=start, total=episodes)
        for ep in bar:
            ep_seed = episode_seed(seed, ep)
            controller = spec.demonstrator(policy, ep_seed + 1, **options)
            obs, info = gym_env.reset(seed=ep_seed)
            done = False
            while not done:
                action = np.asarray(controller(obs, info), dtype=np.float32)
                writer.add_frame(
                    images={m: obs["pixels"][m] for m in spec.modalities},
                    state=obs["agent_pos"],
                    action=action,
                    failure=info["unsafe"],
                    environment_state=[info[k] for k in spec.env_state_names],
                    task=gym_env.task,
                )
                obs, _, terminated, truncated, info = gym_env.step(action)
                done = terminated or truncated
            writer.save_episode()
            if after_episode is not None:
                after_episode(ep)
    durability.write_json_atomically(root / RECORDING_FILE, {**settings, "episodes": episodes, "complete": True})
    return root


def summarize_dataset(root: str | Path, repo_id: str | None = None) -> dict:
    """Summary statistics of a safety dataset, read back through the stock ``LeRobotDataset`` (offline).

    A dataset left by a killed recording is first repaired (:func:`durability.repair_dataset`).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    report = durability.repair_dataset(root)
    if report.episodes == 0:
        raise ValueError(f"{root} holds no complete episode yet")
    ds = LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    cols = ds.hf_dataset.with_format("numpy", columns=[FAILURE_KEY, "episode_index"]
                                     + ([ENV_STATE_KEY] if ENV_STATE_KEY in ds.features else []))
    failure = np.asarray(cols[FAILURE_KEY]).reshape(-1)
    episode = np.asarray(cols["episode_index"]).reshape(-1)
    unsafe_eps = np.unique(episode[failure > 0.5])
    summary = {
        "root": str(root),
        "episodes": int(ds.num_episodes),
        "frames": int(ds.num_frames),
        "fps": int(ds.fps),
        "features": {k: list(v["shape"]) for k, v in ds.features.items() if k.startswith(("observation", "action"))},
        "unsafe_frame_fraction": float(failure.mean()) if failure.size else 0.0,
        "episodes_with_failure": int(unsafe_eps.size),
        "mean_episode_length": float(ds.num_frames / max(ds.num_episodes, 1)),
    }
    if ENV_STATE_KEY in ds.features and failure.size:
        values = np.asarray(cols[ENV_STATE_KEY]).reshape(len(failure), -1)
        names = ds.features[ENV_STATE_KEY].get("names") or [f"{ENV_STATE_KEY}[{i}]" for i in range(values.shape[1])]
        summary["environment_state"] = {
            str(name): {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max())}
            for name, v in zip(names, values.T, strict=False)
        }
    return summary


def format_summary(summary: dict) -> str:
    lines = [
        f"dataset {summary['root']}: {summary['episodes']} episodes, {summary['frames']} frames @ {summary['fps']} fps",
        f"  mean episode length {summary['mean_episode_length']:.1f} frames",
        f"  unsafe frames {100 * summary['unsafe_frame_fraction']:.1f}%, "
        f"episodes with a failure {summary['episodes_with_failure']}/{summary['episodes']}",
    ]
    for name, h in summary.get("environment_state", {}).items():
        lines.append(f"  {name} (privileged) min {h['min']:.3f} mean {h['mean']:.3f} max {h['max']:.3f}")
    lines.append("  features:")
    lines += [f"    {k:<36} {tuple(v)}" for k, v in summary["features"].items()]
    return "\n".join(lines)
