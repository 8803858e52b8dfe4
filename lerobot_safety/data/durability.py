"""Crash-safe recording of LeRobot v3 datasets: a commit record per episode, and offline repair.

LeRobot 0.6 keeps a dataset's parquet files open while recording and writes their footers, the episode
metadata (``meta/episodes``) and the final counts only when the dataset is finalised: a process killed
before that (``kill -9``, SIGTERM, a power cut) leaves files no reader can open, and every episode is lost.
So the :class:`~lerobot_safety.data.writer.SafetyDatasetWriter` makes every saved episode durable:

1. LeRobot saves the episode; the writer closes its files (footers written, metadata flushed) and continues
   in new files as the stock ``LeRobotDataset.resume`` would (:func:`continue_in_new_files`, the one place
   that uses LeRobot internals), so every episode has its own data and metadata file;
2. :func:`write_commit` records the state that is now complete in ``meta/safety_commit.json`` (written
   atomically): the episode and frame counts, the exact ``info.json`` / ``stats.json`` / ``tasks.parquet``
   and the size and sha256 of every data, metadata and video file.

A dataset left by a killed process is repaired offline by :func:`repair_dataset` (``--resume`` and
``summary`` call it): files of the episode that was being written are removed, the metadata files are
restored from the commit, and every committed file is checked against its size and checksum. Nothing a
committed episode holds is touched; at most the episode being saved when the process died is lost.
"""

from __future__ import annotations

import base64
import fcntl
import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_safety.checkpoints import sha256_file

logger = logging.getLogger(__name__)

COMMIT_FILE = "meta/safety_commit.json"
LOCK_FILE = "meta/.safety_recording.lock"
COMMIT_FORMAT = "lerobot_safety.commit/1"
INFO_FILE, STATS_FILE, TASKS_FILE = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
# Folders whose files belong to episodes (LeRobot v3 layout); "images" holds frames of an unsaved episode.
EPISODE_DIRS = ("data", "meta/episodes", "videos")
STAGING_DIR = "images"


class DatasetRepairError(RuntimeError):
    """A dataset cannot be brought back to its last committed state (a committed file is damaged)."""


class DatasetBusyError(RuntimeError):
    """Another live process is recording into this dataset."""


class RecordingLock:
    """An exclusive ``flock`` on ``meta/.safety_recording.lock`` held while a writer records.

    The kernel releases it when the process ends in any way (``kill -9`` included), so a lock left by a
    killed recording never blocks a repair, while a live recording can never be "repaired" under its feet.
    """

    def __init__(self, root: str | Path):
        path = Path(root) / LOCK_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            raise DatasetBusyError(f"{root} is being recorded by another live process; wait for it to end") from None

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None


def write_bytes_atomically(path: Path, data: bytes) -> None:
    """Write ``path`` so that a reader (or a crash) sees either the old or the new content, never a mix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes it private; the dataset's other files are world-readable
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomically(path: Path, data: Any, indent: int | None = 2) -> None:
    """``data`` as JSON at ``path``, atomically; ``indent=None`` writes it compact (Python's C encoder: a
    large record, such as a commit listing every file of a long recording, is encoded several times faster)."""
    text = json.dumps(data, indent=indent) if indent is not None else json.dumps(data, separators=(",", ":"))
    write_bytes_atomically(Path(path), (text + "\n").encode())


def _episode_file_sizes(root: Path) -> dict[str, int]:
    """Size of every regular file under :data:`EPISODE_DIRS`, by POSIX path relative to ``root``.

    A commit lists every file, so one is written per saved episode over a folder that grows by an episode's
    files each time: ``os.scandir`` (file types from the directory entries) keeps that walk cheap where
    ``Path.rglob`` plus a ``stat`` per file made a long recording's commits grow quadratically in cost.
    """
    sizes: dict[str, int] = {}
    pending = [(root / d, d) for d in EPISODE_DIRS]
    while pending:
        folder, rel = pending.pop()
        try:
            entries = list(os.scandir(folder))
        except (FileNotFoundError, NotADirectoryError):
            continue
        for entry in entries:
            name = f"{rel}/{entry.name}"
            if entry.is_dir(follow_symlinks=False):
                pending.append((Path(entry.path), name))
            elif entry.is_file():
                sizes[name] = entry.stat().st_size
    return sizes


def _episode_files(root: Path) -> list[str]:
    return sorted(_episode_file_sizes(root))


def read_commit(root: str | Path) -> dict | None:
    path = Path(root) / COMMIT_FILE
    if not path.is_file():
        return None
    commit = json.loads(path.read_text())
    if commit.get("format") != COMMIT_FORMAT:
        raise DatasetRepairError(f"{path} has format {commit.get('format')!r}, expected {COMMIT_FORMAT!r}")
    return commit


def write_commit(root: str | Path, previous: dict | None = None) -> dict:
    """Record the dataset's current, complete state (call it only right after LeRobot finalised it).

    Files already in ``previous`` are not hashed again (LeRobot never rewrites a closed file).
    """
    root = Path(root)
    known = (previous or {}).get("files", {})
    files = {}
    for rel, size in sorted(_episode_file_sizes(root).items()):
        old = known.get(rel)
        files[rel] = old if old is not None and old["size"] == size else {"size": size,
                                                                         "sha256": sha256_file(root / rel)}
    info = json.loads((root / INFO_FILE).read_text())
    meta = {name: (root / name).read_bytes() if (root / name).is_file() else None
            for name in (INFO_FILE, STATS_FILE, TASKS_FILE)}
    commit = {
        "format": COMMIT_FORMAT,
        "episodes": int(info["total_episodes"]),
        "frames": int(info["total_frames"]),
        "meta": {k: None if v is None else base64.b64encode(v).decode() for k, v in meta.items()},
        "files": files,
    }
    write_json_atomically(root / COMMIT_FILE, commit, indent=None)
    return commit


@dataclass
class RepairReport:
    root: Path
    episodes: int  # complete episodes in the dataset after the repair
    removed: list[str] = field(default_factory=list)  # files of an unfinished episode
    restored: list[str] = field(default_factory=list)  # metadata files reset to the last commit

    @property
    def repaired(self) -> bool:
        return bool(self.removed or self.restored)

    def describe(self) -> str:
        if not self.repaired:
            return f"{self.root}: consistent, {self.episodes} complete episodes"
        return (f"{self.root}: repaired after an interrupted recording: {self.episodes} complete episodes kept; "
                f"removed {len(self.removed)} file(s) of an unfinished episode, restored {self.restored}")


def repair_dataset(root: str | Path, lock_held: bool = False) -> RepairReport:
    """Bring a dataset back to its last committed state (offline; see the module docstring).

    A dataset without a commit record (recorded by stock LeRobot or an older version) is left alone.
    Raises :class:`DatasetRepairError` if a committed file is missing or damaged, and
    :class:`DatasetBusyError` if a live process records into it (``lock_held``: the caller is that process).
    """
    root = Path(root)
    if not lock_held and (root / "meta").is_dir():
        lock = RecordingLock(root)
        try:
            return repair_dataset(root, lock_held=True)
        finally:
            lock.release()
    commit = read_commit(root)
    if commit is None:
        info = root / INFO_FILE
        episodes = json.loads(info.read_text()).get("total_episodes", 0) if info.is_file() else 0
        return RepairReport(root, int(episodes))
    report = RepairReport(root, commit["episodes"])
    files = commit["files"]
    present = set(_episode_files(root))
    for rel, entry in files.items():
        path = root / rel
        if rel not in present or path.stat().st_size != entry["size"]:
            raise DatasetRepairError(
                f"committed file {path} is missing or has another size than when it was written: the dataset "
                "was damaged outside the recording, refusing to repair it"
            )
    for rel in sorted(present - set(files)):
        (root / rel).unlink()
        report.removed.append(rel)
    staging = root / STAGING_DIR
    if staging.is_dir():
        report.removed += sorted(p.relative_to(root).as_posix() for p in staging.rglob("*") if p.is_file())
        shutil.rmtree(staging)
    for tmp in (root / "meta").glob(".*.tmp"):
        tmp.unlink()
        report.removed.append(tmp.relative_to(root).as_posix())
    for name, encoded in commit["meta"].items():
        path = root / name
        expected = None if encoded is None else base64.b64decode(encoded)
        current = path.read_bytes() if path.is_file() else None
        if current != expected:
            if expected is None:
                path.unlink()
            else:
                write_bytes_atomically(path, expected)
            report.restored.append(name)
    if report.repaired:
        # only now are the committed files read in full: a repair is rare, a silent bad byte is not acceptable
        for rel, entry in files.items():
            if sha256_file(root / rel) != entry["sha256"]:
                raise DatasetRepairError(f"committed file {root / rel} fails its sha256 check: it was modified")
        for d in EPISODE_DIRS:  # drop folders emptied by the removal
            for sub in sorted((root / d).rglob("*"), reverse=True) if (root / d).is_dir() else []:
                if sub.is_dir() and not any(sub.iterdir()):
                    sub.rmdir()
        logger.warning(report.describe())
    return report


def continue_in_new_files(dataset) -> None:
    """Complete every file of a LeRobot dataset on disk and continue it, in new files, like a resume would.

    The one place that uses LeRobot internals (0.6.1): it closes the data and metadata parquet writers
    (their footers written, the metadata buffer flushed) and leaves the writer in the state the stock
    ``LeRobotDataset.resume`` leaves it in (the last episode as ``meta.episodes[-1]``, no "latest" episode,
    the statistics as read back from ``stats.json``), so the next episode starts new data / metadata / video
    files exactly as after a resume, without re-reading every episode's metadata (which would make
    recording quadratic in the number of episodes). ``tests/data/test_durability.py`` checks the resulting
    layout against a real resume and fails loudly if LeRobot changes.
    """
    from lerobot.datasets.io_utils import load_stats

    writer, meta = dataset.writer, dataset.meta
    needed = [(writer, "close_writer"), (writer, "_latest_episode"), (meta, "_close_writer"),
              (meta, "latest_episode"), (meta, "episodes"), (meta, "stats")]
    absent = [f"{type(o).__name__}.{a}" for o, a in needed if not hasattr(o, a)]
    if absent or meta.latest_episode is None:
        raise RuntimeError(f"LeRobot's dataset writer changed (missing {absent or 'the saved episode'}): "
                           "lerobot_safety.data.durability.continue_in_new_files must be adapted")
    writer.close_writer()
    meta._close_writer()
    meta.episodes = [{k: v[0] if isinstance(v, list) else v for k, v in meta.latest_episode.items()}]
    meta.latest_episode = None
    writer._latest_episode = None
    meta.stats = load_stats(dataset.root)


def release_for_reading(dataset) -> None:
    """After :func:`continue_in_new_files` and ``finalize``: let LeRobot reload the episode metadata on read."""
    dataset.meta.episodes = None
