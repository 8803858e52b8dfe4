"""Shared fixtures. Tests never touch the network: the Hub is offline for every test."""

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ROOT = Path(__file__).resolve().parents[1]


def cli(name: str) -> str:
    """Path of a console script of the active environment (stock LeRobot CLIs included)."""
    import sys

    candidate = Path(sys.executable).parent / name
    found = str(candidate) if candidate.exists() else shutil.which(name)
    if not found:
        pytest.fail(f"console script {name!r} is not installed: run scripts/test.sh")
    return found


@pytest.fixture(scope="session")
def tiny_unicycle_dataset(tmp_path_factory) -> Path:
    """A small recorded Thermal Unicycle safety dataset (16x16 images), shared by the session."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("datasets") / "thermal_unicycle_tiny"
    return record_dataset(episodes=8, root=root, seed=7, image_size=16, progress=False)
