"""Record safety datasets from our simulated environments (``lerobot-safety record``)."""

from __future__ import annotations

import importlib
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, Self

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
RECORDING_SETTINGS = ("env", "seed", "image_size", "max_steps", "policy", "options", "use_videos", "terminal")


def check_resume_settings(root: Path, settings: dict) -> None:
    """Raise unless ``settings`` are those the recording at ``root`` was started with (naming each difference)."""
    path = root / RECORDING_FILE
    if not path.is_file():
        raise ValueError(f"cannot resume {root}: {path} is missing, so its recording settings are unknown")
    stored = json.loads(path.read_text())
    differ = [f"{k}: recorded with {stored.get(k)!r}, asked for {settings.get(k)!r}" for k in RECORDING_SETTINGS
              if _json_value(stored.get(k)) != _json_value(settings.get(k))]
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
    workers: int | None = 1,
    terminal: bool = False,
) -> Path:
    """Record ``episodes`` episodes of a registered env (with ``resume``: until the dataset holds that many).

    ``policy`` names one of the env's demonstrators (:attr:`EnvSpec.demonstrators`, default
    :attr:`EnvSpec.default_demonstrator`; for the Thermal Unicycle ``random`` is the paper's data, ``goal``
    teleop-like goal-directed driving, ``stay``), built per episode with ``options`` (e.g. ``{"goal": (0, 0)}``:
    park on the hot plate). Episodes start from the env's data-collection distribution and last at most
    ``max_steps`` frames (default :attr:`EnvSpec.default_max_steps`) or until the env ends them.
    ``after_episode(i)`` is called after episode ``i`` is saved (used by tests to simulate an interruption).

    ``workers > 1`` simulates episodes in that many ``spawn``-ed processes (each builds the env once) while this
    process writes them strictly in episode order, so the dataset is the same whatever the worker count;
    ``None`` or ``0``: :func:`default_workers`. ``1`` records in this process.

    ``terminal`` also records ``observation.terminal`` (which episodes the env ended by leaving its valid state
    space, rather than the time limit): the labels of a world model's continuation head. A resumed recording
    keeps the choice it was started with.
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
    if workers is not None and workers < 0:
        raise ValueError(f"workers must be >= 0 (0: one per CPU core), got {workers}")
    if progress:  # one bar for the recording, not one per saved episode from `datasets`
        import datasets

        datasets.disable_progress_bars()
    root = Path(root)
    repo_id = repo_id or f"local/{root.name}"
    settings = {"env": env, "seed": seed, "image_size": image_size, "max_steps": max_steps, "policy": policy,
                "options": options, "use_videos": use_videos}
    if terminal:  # (absent from recordings without it, which keep their settings file as before)
        settings["terminal"] = True
    if resume and (root / "meta" / "info.json").is_file():  # (anything else: the writer says what is wrong)
        check_resume_settings(root, settings)
    workers = default_workers() if not workers else workers
    spec_for_workers = _spec_for_workers(spec) if workers > 1 else None
    if workers > 1 and spec_for_workers is None:
        logger.warning("env %r cannot be sent to worker processes (its spec does not pickle and no module defines it "
                       "at import): recording in this process", env)
        workers = 1
    # in this process: the env is built before anything is written (a bad env leaves no dataset behind)
    gym_env = spec.make_env(image_size, max_steps) if workers == 1 else None
    if resume:
        writer = SafetyDatasetWriter.resume(root, repo_id)
        if writer.image_shapes.get(spec.modalities[0], (None,))[0] != image_size:
            writer.close()
            raise ValueError(f"cannot resume {root}: it stores images of shape {writer.image_shapes}")
        if writer.records_terminal != terminal:
            writer.close()
            raise ValueError(f"cannot resume {root}: it was recorded {'with' if writer.records_terminal else 'without'} "
                             f"observation.terminal; resume {'with' if writer.records_terminal else 'without'} "
                             "terminal (--terminal)")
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
            terminal=terminal,
        )
        durability.write_json_atomically(root / RECORDING_FILE, {**settings, "episodes": episodes, "complete": False})
    with writer:
        start = writer.num_episodes
        bar = tqdm(total=episodes, initial=start, desc=f"recording {env}", unit="ep", disable=not progress)
        todo = range(start, episodes)
        if gym_env is not None or not todo:
            recorded = (simulate_episode(spec, gym_env, policy, options, seed, ep) for ep in todo)
            _write_episodes(writer, recorded, start, bar, after_episode)
        else:
            with _EpisodePool(spec_for_workers, min(workers, len(todo)), image_size, max_steps, policy,
                              options) as pool:
                _write_episodes(writer, pool.episodes(seed, todo), start, bar, after_episode)
        bar.close()
    durability.write_json_atomically(root / RECORDING_FILE, {**settings, "episodes": episodes, "complete": True})
    return root


def default_workers() -> int:
    """Worker processes of a recording by default: the CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # (not on Linux)
        return max(1, os.cpu_count() or 1)


def simulate_episode(spec, gym_env, policy: str, options: dict, seed: int, episode_index: int) -> dict:
    """One whole episode of ``gym_env`` driven by the env's demonstrator: the frames, ready for the writer
    (each with ``terminal``: whether the env terminated the episode after it, not a time limit)."""
    ep_seed = episode_seed(seed, episode_index)
    controller = spec.demonstrator(policy, ep_seed + 1, **options)
    obs, info = gym_env.reset(seed=ep_seed)
    frames, done = [], False
    while not done:
        action = np.asarray(controller(obs, info), dtype=np.float32)
        frames.append({
            "images": {m: np.array(obs["pixels"][m]) for m in spec.modalities},
            "state": np.array(obs["agent_pos"]),
            "action": action.copy(),  # (the env may change the array it is given)
            "failure": info["unsafe"],
            "environment_state": [info[k] for k in spec.env_state_names],
            "task": gym_env.task,
        })
        obs, _, terminated, truncated, info = gym_env.step(action)
        frames[-1]["terminal"] = bool(terminated)
        done = terminated or truncated
    return {"index": episode_index, "frames": frames}


def _write_episodes(writer: SafetyDatasetWriter, recorded: Iterable[dict], start: int, bar,
                    after_episode: Callable[[int], None] | None) -> None:
    for expected, episode in enumerate(recorded, start):
        if episode["index"] != expected:  # (cannot happen: the pool yields in order; the data would be wrong)
            raise RuntimeError(f"episode {episode['index']} arrived where episode {expected} belongs")
        for frame in episode["frames"]:
            if not writer.records_terminal:
                frame = {k: v for k, v in frame.items() if k != "terminal"}
            writer.add_frame(**frame)
        writer.save_episode()
        bar.update(1)
        if after_episode is not None:
            after_episode(expected)


# --- worker processes -------------------------------------------------------------------------------------
_WORKER: dict = {}


def _watch_parent() -> None:
    """End this worker when the recording process is gone (also after SIGKILL, which leaves it no say)."""
    parent = multiprocessing.parent_process()
    if parent is not None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)


def _spec_for_workers(spec) -> bytes | tuple[str, str] | None:
    """How worker processes get ``spec``: pickled, else by name from the module that registers it at import."""
    try:  # (a spec registered at run time with module-level callables)
        return pickle.dumps(spec)
    except (pickle.PicklingError, AttributeError, TypeError):
        pass
    module = sys.modules.get(getattr(spec.make_env, "__module__", None) or "")
    if module is not None and module.__name__ != "__main__" and any(v is spec for v in vars(module).values()):
        return module.__name__, spec.name  # (the built-in envs: ``ENV_SPEC = register_env(...)``)
    return None


def _init_worker(spec_for_workers, image_size: int, max_steps: int, policy: str, options: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the parent decides
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one rasteriser thread per worker (before any GL context)
    threading.Thread(target=_watch_parent, daemon=True, name="watch-parent").start()
    try:  # never raise here: a pool replaces a worker whose initializer fails, forever
        if isinstance(spec_for_workers, bytes):
            spec = pickle.loads(spec_for_workers)
        else:
            importlib.import_module(spec_for_workers[0])
            spec = get_env(spec_for_workers[1])
        _WORKER.update(spec=spec, env=spec.make_env(image_size, max_steps), policy=policy, options=options)
    except Exception as e:  # noqa: BLE001  (raised with the first episode asked of this worker)
        _WORKER["error"] = e


def _worker_episode(seed: int, episode_index: int) -> dict:
    w = _WORKER
    try:
        if "error" in w:
            raise RuntimeError(f"the worker could not build the env: {type(w['error']).__name__}: {w['error']}")
        return simulate_episode(w["spec"], w["env"], w["policy"], w["options"], seed, episode_index)
    except Exception as e:  # the parent re-raises it (with this traceback attached by multiprocessing)
        raise RuntimeError(f"recording episode {episode_index} failed in worker process {os.getpid()}: "
                           f"{type(e).__name__}: {e}") from e


class _EpisodePool:
    """``spawn``-ed processes simulating episodes; :meth:`episodes` yields them in order, a few in flight."""

    def __init__(self, spec_for_workers, workers: int, image_size: int, max_steps: int, policy: str, options: dict):
        self.workers = workers
        # spawn, not fork: MuJoCo's EGL contexts and torch's threads do not survive a fork
        self.pool = multiprocessing.get_context("spawn").Pool(
            workers, initializer=_init_worker, initargs=(spec_for_workers, image_size, max_steps, policy, options))
        # a pool replaces a worker that dies (segfault, OOM kill) but loses its task: watch the first ones
        self._processes = list(getattr(self.pool, "_pool", []))

    def _result(self, pending, episode_index: int) -> dict:
        while not pending.ready():
            pending.wait(1.0)
            dead = [p for p in self._processes if p.exitcode not in (None, 0)]
            if dead and not pending.ready():
                raise RuntimeError(f"a worker process died (exit code {dead[0].exitcode}) while episode "
                                   f"{episode_index} was being recorded; the episodes before it are saved")
        return pending.get()

    def episodes(self, seed: int, indices: Iterable[int]) -> Iterator[dict]:
        pending: deque = deque()
        indices = iter(indices)
        for ep in indices:  # bounded: at most two episodes per worker are held in memory
            pending.append((ep, self.pool.apply_async(_worker_episode, (seed, ep))))
            if len(pending) >= 2 * self.workers:
                break
        while pending:
            episode = self._result(*reversed(pending.popleft()))
            for ep in indices:
                pending.append((ep, self.pool.apply_async(_worker_episode, (seed, ep))))
                break
            yield episode

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.pool.close()
        else:  # an error or an interrupt: the episodes in flight are not wanted
            self.pool.terminate()
        self.pool.join()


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
        (f"  unsafe frames {100 * summary['unsafe_frame_fraction']:.1f}%, "
         f"episodes with a failure {summary['episodes_with_failure']}/{summary['episodes']}"),
    ]
    for name, h in summary.get("environment_state", {}).items():
        lines.append(f"  {name} (privileged) min {h['min']:.3f} mean {h['mean']:.3f} max {h['max']:.3f}")
    lines.append("  features:")
    lines += [f"    {k:<36} {tuple(v)}" for k, v in summary["features"].items()]
    return "\n".join(lines)
