"""Shared fixtures. Tests never touch the network: the Hub is offline for every test."""

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ.get("PYTEST_XDIST_WORKER"):  # parallel test workers (scripts/test.sh): one torch thread each
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parents[1]


def cli(name: str) -> str:
    """Path of a console script of the active environment (stock LeRobot CLIs included)."""
    import sys

    candidate = Path(sys.executable).parent / name
    found = str(candidate) if candidate.exists() else shutil.which(name)
    if not found:
        pytest.fail(f"console script {name!r} is not installed: run scripts/test.sh")
    return found


def walk_json(obj, path=""):
    """Every ``(path, value)`` of a JSON-like tree (dicts and lists), children before their parent."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from walk_json(v, f"{path}/{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from walk_json(v, f"{path}[{i}]")
    yield path, obj


@pytest.fixture(scope="session")
def tiny_unicycle_dataset(tmp_path_factory) -> Path:
    """A small recorded Thermal Unicycle safety dataset (16x16 images), shared by the session."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("datasets") / "thermal_unicycle_tiny"
    return record_dataset(episodes=8, root=root, seed=7, image_size=16, progress=False)


def cli_env() -> dict[str, str]:
    """Environment for stock LeRobot CLI subprocesses: offline, one torch thread, plugins importable.

    One thread per subprocess: on a small shared CPU torch's default threads oversubscribe it (10-30x slower).
    """
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")
    # the plugin packages must be importable by lerobot-train even before an editable install
    extra = [str(REPO_ROOT), str(REPO_ROOT / "plugins" / "lerobot_policy_safety"),
             str(REPO_ROOT / "plugins" / "lerobot_env_safety")]
    env["PYTHONPATH"] = os.pathsep.join(extra + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


UNICYCLE_32_EPISODES, UNICYCLE_32_SEED = 150, 3


@pytest.fixture(scope="session")
def unicycle_32_dataset(tmp_path_factory) -> Path:
    """Thermal Unicycle, 150 episodes of lossless 32x32 PNG frames (video codecs blur the small vehicle and
    its IR brightness, i.e. the very heat cue the world models must learn); shared by the training tests."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("rssm_data") / "thermal_unicycle_32"
    return record_dataset(episodes=UNICYCLE_32_EPISODES, root=root, seed=UNICYCLE_32_SEED, image_size=32,
                          progress=False)


def reproduce_tiny(study: str, out: Path, timeout: float):
    """``lerobot-safety reproduce <study> --profile tiny`` into ``out`` (seed 0, CPU), as a user runs it."""
    import subprocess

    return subprocess.run([cli("lerobot-safety"), "reproduce", study, "--profile", "tiny", "--out", str(out),
                           "--seed", "0", "--device", "cpu"], check=False, capture_output=True, text=True,
                          timeout=timeout)
