"""`record --workers N`: episodes simulated in worker processes give the same dataset as in this process.

The reference is always ``workers=1`` (in-process, no pool) with the same seed; a failing worker surfaces
in this process naming its episode, keeps the committed episodes before it and leaves no process behind.
"""

import multiprocessing
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, cli_env

from lerobot_safety.data import durability
from lerobot_safety.data.recording import RECORDING_FILE, episode_seed, record_dataset, summarize_dataset
from lerobot_safety.envs.base import EnvSpec, SafetySpec
from lerobot_safety.registry import ENVS, register_env

BROKEN, BROKEN_GYM_ID, FAILING_EPISODE, SEED = "broken_heat", "lerobot_safety_tests/BrokenHeat-v0", 2, 3


def _frames(root: Path) -> list[dict]:
    """Every frame of a dataset as read back by the stock LeRobotDataset: its tensors and its task."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(f"local/{root.name}", root=root)
    return [ds[i] for i in range(len(ds))]


def _meta(root: Path) -> dict:
    """The metadata that does not depend on when the recording ran."""
    import json

    import pyarrow.parquet as pq

    out = {"info": json.loads((root / "meta/info.json").read_text()),
           "stats": json.loads((root / "meta/stats.json").read_text()),
           "recording": json.loads((root / RECORDING_FILE).read_text())}
    out["episodes"] = [pq.read_table(p).to_pydict() for p in sorted((root / "meta/episodes").rglob("*.parquet"))]
    out["tasks"] = pq.read_table(root / "meta/tasks.parquet").to_pydict()
    return out


def _assert_same(a: Path, b: Path, same_recording_record: bool = True) -> None:
    fa, fb = _frames(a), _frames(b)
    assert len(fa) == len(fb) > 0
    for i, (x, y) in enumerate(zip(fa, fb, strict=True)):
        assert sorted(x) == sorted(y)
        for key in x:
            if hasattr(x[key], "shape"):
                assert x[key].dtype == y[key].dtype and np.array_equal(np.asarray(x[key]), np.asarray(y[key])), \
                    f"frame {i}: {key} differs"
            else:
                assert x[key] == y[key], f"frame {i}: {key} differs"
    ma, mb = _meta(a), _meta(b)
    if not same_recording_record:  # (an unfinished recording of more episodes against a finished one)
        del ma["recording"], mb["recording"]
    assert ma == mb


@pytest.mark.parametrize("env, settings", [
    ("thermal_unicycle", {"episodes": 5, "image_size": 16, "max_steps": 12}),
    ("wax_melting", {"episodes": 3, "image_size": 16, "max_steps": 6}),
])
def test_two_workers_record_the_same_dataset_as_one(tmp_path, env, settings):
    one = record_dataset(env=env, root=tmp_path / "one", seed=SEED, progress=False, workers=1, **settings)
    two = record_dataset(env=env, root=tmp_path / "two", seed=SEED, progress=False, workers=2, **settings)
    assert not multiprocessing.active_children()
    assert summarize_dataset(two)["episodes"] == settings["episodes"]
    _assert_same(one, two)


# --- a throw-away env whose demonstrator fails on one episode (module level: the workers unpickle it) ------
class _HeatEnv:
    task = "stay cool"

    def __init__(self, max_steps: int):
        self.max_steps = max_steps

    def _obs(self):
        return {"pixels": {"rgb": np.full((8, 8, 3), 10 * self.t, np.uint8)}, "agent_pos": np.full(2, self.t, np.float32)}

    def _info(self):
        return {"unsafe": self.t >= 3, "heat": 0.1 * self.t}

    def reset(self, seed=None):
        self.t = 0
        return self._obs(), self._info()

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, False, self.t >= self.max_steps, self._info()


def _make_heat_env(image_size: int, max_steps: int) -> _HeatEnv:
    return _HeatEnv(max_steps)


def _fails_on_one_episode(seed: int, **options):
    if seed == episode_seed(SEED, FAILING_EPISODE) + 1:  # recording.py seeds the demonstrator with seed + 1
        raise ValueError("demonstrator broke")
    return lambda obs, info: np.zeros(2, np.float32)


@pytest.fixture()
def broken_registered():
    register_env(EnvSpec(
        name=BROKEN, gym_id=BROKEN_GYM_ID, entry_point=_HeatEnv, fps=10, robot_type="toy", state_names=("a", "b"),
        action_names=("u", "v"), env_state_names=("heat",), modalities=("rgb",),
        safety=SafetySpec("heat", 0.25, "unsafe iff heat > 0.25"), make_env=_make_heat_env,
        demonstrators={"fails": _fails_on_one_episode}, default_demonstrator="fails", default_image_size=8,
    ), replace=True)
    yield
    ENVS.unregister(BROKEN)


def test_a_failing_worker_names_its_episode_keeps_the_ones_before_and_leaves_no_process(tmp_path, broken_registered):
    root = tmp_path / "broken"
    with pytest.raises(RuntimeError, match=f"episode {FAILING_EPISODE} failed .*ValueError: demonstrator broke"):
        record_dataset(env=BROKEN, episodes=6, root=root, seed=SEED, max_steps=5, progress=False, workers=2)
    assert not multiprocessing.active_children()
    assert not durability.repair_dataset(root).repaired  # closed cleanly
    assert summarize_dataset(root)["episodes"] == FAILING_EPISODE
    reference = record_dataset(env=BROKEN, episodes=FAILING_EPISODE, root=tmp_path / "ref", seed=SEED, max_steps=5,
                               progress=False, workers=1)
    _assert_same(root, reference, same_recording_record=False)


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def _committed(root: Path) -> int:
    try:
        commit = durability.read_commit(root)
    except (ValueError, OSError):  # (not written yet, or being written)
        return 0
    return commit["episodes"] if commit else 0


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _default_sigint() -> None:
    """In the child before exec: SIGINT with its default disposition and unblocked, as in a terminal (an ignored
    or blocked SIGINT of the test runner would otherwise be inherited)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="lists processes through Linux /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_a_killed_or_interrupted_recording_with_workers_leaves_no_process(tmp_path, sig):
    root = tmp_path / "killed"
    cmd = [cli("lerobot-safety"), "record", "--env", "thermal_unicycle", "--episodes", "400", "--root", str(root),
           "--seed", "1", "--image-size", "16", "--max-steps", "40", "--workers", "2"]
    proc = subprocess.Popen(cmd, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            preexec_fn=_default_sigint)
    try:
        deadline = time.monotonic() + 240
        while _committed(root) < 1:
            assert proc.poll() is None, "the recording ended before it could be killed"
            assert time.monotonic() < deadline, "no episode committed in time"
            time.sleep(0.05)
        workers = _descendants(proc.pid)
        assert workers, "no worker process was started"
    finally:
        os.kill(proc.pid, sig)
        proc.wait(timeout=120)
    assert proc.returncode == (-sig if sig == signal.SIGKILL else 130)
    deadline = time.monotonic() + 30
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in workers if _alive(p)], "worker processes outlived the recording"
    assert summarize_dataset(root)["episodes"] >= 1
