"""Frame-by-frame writer of safety datasets (LeRobot v3), for simulation and real robots alike.

Example (a real-robot script recording RGB + tactile)::

    from lerobot_safety.data import SafetyDatasetWriter

    with SafetyDatasetWriter.create(
        root="data/pour", repo_id="me/pour", fps=15,
        image_shapes={"rgb": (224, 224), "tactile": (224, 224)},
        state_names=["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"],
        action_names=["dx", "dy", "dz", "rx", "ry", "rz", "grip"],
    ) as writer:
        for episode in episodes:
            for frame in episode:
                writer.add_frame(images={"rgb": rgb, "tactile": tac}, state=s, action=a,
                                 failure=spilled, task="pour rice")
            writer.save_episode()

Every saved episode is durable the moment ``save_episode`` returns: the dataset is finalised and a commit
record written (:mod:`lerobot_safety.data.durability`), so even ``kill -9`` loses at most the episode being
recorded; ``SafetyDatasetWriter.resume`` (and ``lerobot-safety summary``) repair what a killed process left,
offline. Ctrl-C or SIGTERM while an episode is being saved is held back until it is committed. Leaving the
``with`` block (also by an exception) discards a partially recorded episode and closes the dataset.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import signal
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_safety.data import durability
from lerobot_safety.data.schema import (
    ACTION_KEY,
    ENV_STATE_KEY,
    FAILURE_KEY,
    STATE_KEY,
    TERMINAL_KEY,
    check_safety_dataset_features,
    image_key,
    recorded_modalities,
    safety_features,
)

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def signals_deferred():
    """Hold SIGINT / SIGTERM back while the block runs, then deliver them (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = {s: signal.signal(s, lambda signum, _frame: received.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if received:
            logger.warning("signal %s arrived while an episode was being saved: delivered now that it is committed",
                           received[0])
            signal.raise_signal(received[0])


def _is_lerobot_dataset(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file()


def prepare_root(root: str | Path, *, overwrite: bool = False, resume: bool = False) -> Path:
    """Check what is at ``root`` before anything is written; raise a clear error on conflicts.

    * absent or empty: fine;
    * an existing dataset: an error unless ``overwrite`` (then it is deleted) or ``resume``;
    * anything else (a non-empty folder that is not a LeRobot dataset, a file): always an error, so
      that a mistyped ``--root`` can never delete unrelated data.
    """
    root = Path(root)
    if overwrite and resume:
        raise ValueError("choose at most one of overwrite and resume")
    if root.is_file():
        raise FileExistsError(f"{root} is a file, not a dataset folder")
    if not root.exists() or not any(root.iterdir()):
        if resume:
            raise FileNotFoundError(f"cannot resume: there is no dataset at {root}")
        return root
    if not _is_lerobot_dataset(root):
        raise FileExistsError(
            f"{root} exists, is not empty and is not a LeRobot dataset (no meta/info.json); "
            "refusing to touch it. Choose another --root."
        )
    if overwrite:
        shutil.rmtree(root)
        return root
    if resume:
        return root
    raise FileExistsError(
        f"a dataset already exists at {root}; pass --overwrite to replace it or --resume to append episodes"
    )


class SafetyDatasetWriter:
    """Writes frames in the safety schema (see :mod:`lerobot_safety.data.schema`) to a LeRobot dataset."""

    def __init__(self, dataset: LeRobotDataset):
        check_safety_dataset_features(dataset.meta.features)
        self.dataset = dataset
        self._lock = durability.RecordingLock(dataset.root)
        self._commit = durability.read_commit(dataset.root)
        if self._commit is None:  # a new dataset (or one without a record): its state now is the first commit
            self._commit = durability.write_commit(dataset.root)
        feats = dataset.meta.features
        self.modalities = recorded_modalities(feats)
        self.image_shapes = {m: tuple(feats[image_key(m)]["shape"]) for m in self.modalities}
        self.state_dim = feats[STATE_KEY]["shape"][0]
        self.action_dim = feats[ACTION_KEY]["shape"][0]
        self.env_state_dim = feats[ENV_STATE_KEY]["shape"][0] if ENV_STATE_KEY in feats else None
        self.records_terminal = TERMINAL_KEY in feats
        self._closed = False

    # ------------------------------------------------------------------ constructors
    @classmethod
    def create(
        cls,
        root: str | Path,
        repo_id: str,
        fps: int,
        image_shapes: Mapping[str, tuple[int, int]],
        state_names: Sequence[str],
        action_names: Sequence[str],
        env_state_names: Sequence[str] | None = None,
        robot_type: str | None = None,
        use_videos: bool = False,
        overwrite: bool = False,
        image_writer_threads: int = 0,
        terminal: bool = False,
    ) -> SafetyDatasetWriter:
        """A new safety dataset at ``root``; ``terminal`` also records ``observation.terminal`` per frame."""
        features = safety_features(image_shapes, state_names, action_names, env_state_names, use_videos, terminal)
        root = prepare_root(root, overwrite=overwrite)
        if root.exists():  # LeRobotDataset.create wants to make the folder itself
            root.rmdir()
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=fps,
            features=features,
            root=root,
            robot_type=robot_type,
            use_videos=use_videos,
            image_writer_threads=image_writer_threads,
        )
        return cls(dataset)

    @classmethod
    def resume(cls, root: str | Path, repo_id: str | None = None,
               image_writer_threads: int = 0) -> SafetyDatasetWriter:
        """Append to an existing dataset, first repairing what an interrupted (even killed) recording left."""
        root = prepare_root(root, resume=True)
        report = durability.repair_dataset(root)
        if report.repaired:
            logger.warning(report.describe())
        repo_id = repo_id or f"local/{root.name}"
        dataset = LeRobotDataset.resume(repo_id=repo_id, root=root, video_backend="pyav",
                                        image_writer_threads=image_writer_threads)
        return cls(dataset)

    # ------------------------------------------------------------------ writing
    @property
    def num_episodes(self) -> int:
        return self.dataset.meta.total_episodes

    def _image(self, modality: str, value: Any) -> np.ndarray:
        img = np.asarray(value)
        expected = self.image_shapes[modality]
        if img.ndim == 2:  # single-channel stream (IR, tactile): store with 3 channels
            img = np.repeat(img[:, :, None], 3, axis=2)
        if img.shape != expected:
            raise ValueError(f"{modality} image has shape {img.shape}, the dataset stores {expected}")
        if img.dtype != np.uint8:
            raise ValueError(f"{modality} image must be uint8 (0..255), got {img.dtype}")
        return img

    @staticmethod
    def _vector(name: str, value: Any, dim: int) -> np.ndarray:
        vec = np.asarray(value, dtype=np.float32).reshape(-1)
        if vec.shape != (dim,):
            raise ValueError(f"{name} must have {dim} values, got shape {np.shape(value)}")
        if not np.all(np.isfinite(vec)):
            raise ValueError(f"{name} contains NaN or inf: {vec}")
        return vec

    def add_frame(
        self,
        *,
        images: Mapping[str, Any],
        state: Any,
        action: Any,
        failure: bool | float,
        environment_state: Any | None = None,
        task: str = "",
        terminal: bool | float | None = None,
    ) -> None:
        """Buffer one frame of the current episode (validated before anything is buffered).

        ``terminal`` (datasets with ``observation.terminal`` only, where it is required): whether the env
        terminated the episode with this frame's action (not a time limit)."""
        if self._closed:
            raise RuntimeError("the writer is closed")
        if set(images) != set(self.modalities):
            raise ValueError(f"frame has image streams {sorted(images)}, the dataset records {self.modalities}")
        fail = float(failure)
        if fail not in (0.0, 1.0):
            raise ValueError(f"failure must be 0/1 (or a bool), got {failure!r}")
        frame: dict[str, Any] = {image_key(m): self._image(m, images[m]) for m in self.modalities}
        frame[STATE_KEY] = self._vector(STATE_KEY, state, self.state_dim)
        frame[ACTION_KEY] = self._vector(ACTION_KEY, action, self.action_dim)
        frame[FAILURE_KEY] = np.array([fail], dtype=np.float32)
        if self.env_state_dim is not None:
            if environment_state is None:
                raise ValueError(f"this dataset records {ENV_STATE_KEY}; pass environment_state")
            frame[ENV_STATE_KEY] = self._vector(ENV_STATE_KEY, environment_state, self.env_state_dim)
        elif environment_state is not None:
            raise ValueError(f"this dataset has no {ENV_STATE_KEY} feature")
        if self.records_terminal:
            if terminal is None:
                raise ValueError(f"this dataset records {TERMINAL_KEY}; pass terminal (True on the frame whose "
                                 "action made the env terminate the episode)")
            end = float(terminal)
            if end not in (0.0, 1.0):
                raise ValueError(f"terminal must be 0/1 (or a bool), got {terminal!r}")
            frame[TERMINAL_KEY] = np.array([end], dtype=np.float32)
        elif terminal is not None:
            raise ValueError(f"this dataset has no {TERMINAL_KEY} feature (record it with terminal=True)")
        frame["task"] = task
        self.dataset.add_frame(frame)

    def save_episode(self) -> None:
        """Save the buffered episode; when this returns it is complete on disk and committed.

        If saving fails, the dataset is rolled back to the last committed episode and the writer closed.
        """
        if self._closed:
            raise RuntimeError("the writer is closed")
        if not self.dataset.has_pending_frames():
            raise ValueError("cannot save an empty episode: add frames first")
        with signals_deferred():
            try:
                self.dataset.save_episode()
                durability.continue_in_new_files(self.dataset)
                self._commit = durability.write_commit(self.dataset.root, self._commit)
            except BaseException:
                self._abort()
                raise

    def _abort(self) -> None:
        """Close after a failed save: whatever the half-saved episode wrote is rolled back."""
        self._closed = True
        with contextlib.suppress(Exception):
            self.dataset.clear_episode_buffer()  # LeRobot's buffer may be half consumed by the failed save
        with contextlib.suppress(Exception):
            self.dataset.finalize()
        try:
            durability.repair_dataset(self.dataset.root, lock_held=True)
        finally:
            self._lock.release()

    def discard_episode(self) -> None:
        """Drop the frames buffered for the current episode (nothing of it reaches the dataset)."""
        if self.dataset.has_pending_frames():
            self.dataset.clear_episode_buffer()

    def close(self) -> None:
        """Finalise the dataset (idempotent). A pending, unsaved episode is discarded."""
        if self._closed:
            return
        if self.dataset.has_pending_frames():
            logger.warning("discarding an unsaved, partially recorded episode")
            self.discard_episode()
        self.dataset.finalize()
        durability.release_for_reading(self.dataset)
        self._closed = True
        try:  # removes the staged frames of a discarded episode, if any
            durability.repair_dataset(self.dataset.root, lock_held=True)
        finally:
            self._lock.release()

    def __enter__(self) -> SafetyDatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
