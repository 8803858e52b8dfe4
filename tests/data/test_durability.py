"""Recordings survive being killed: every saved episode is durable, repair and resume work offline.

The reference for "nothing lost" is always an uninterrupted recording with the same seed: a killed and
resumed recording must give the same files (data, episode metadata, info, stats, tasks, recording record).
"""

import json
import os
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
from conftest import cli, cli_env

from lerobot_safety.data import durability
from lerobot_safety.data.recording import record_dataset, summarize_dataset
from lerobot_safety.data.writer import SafetyDatasetWriter

SETTINGS = {"seed": 4, "image_size": 16, "max_steps": 40}


def test_commit_lists_every_file_under_the_episode_folders_with_its_size(tmp_path):
    """The commit's walk (os.scandir) against Path.rglob: nested and hidden files, a file symlink, nothing
    outside the episode folders, no folders."""
    root = tmp_path / "ds"
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "episodes" / "chunk-000" / "deep").mkdir(parents=True)
    (root / "images" / "frame").mkdir(parents=True)  # staging frames of an unsaved episode: not listed
    (root / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"x" * 17)
    (root / "meta" / "episodes" / "chunk-000" / "deep" / ".hidden").write_bytes(b"yy")
    (root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").write_bytes(b"")
    (root / "meta" / "info.json").write_text("{}")
    (root / "images" / "frame" / "0.png").write_bytes(b"z")
    os.symlink(root / "data" / "chunk-000" / "file-000.parquet", root / "data" / "link.parquet")
    expected = {p.relative_to(root).as_posix(): p.stat().st_size for d in durability.EPISODE_DIRS
                if (root / d).is_dir() for p in (root / d).rglob("*") if p.is_file()}
    assert durability._episode_file_sizes(root) == expected
    assert expected == {"data/chunk-000/file-000.parquet": 17, "data/link.parquet": 17,
                        "meta/episodes/chunk-000/deep/.hidden": 2, "meta/episodes/chunk-000/file-000.parquet": 0}
    assert durability._episode_files(root) == sorted(expected)


def _snapshot(root):
    """Every file of a dataset, parsed (parquet tables, JSON), keyed by its path: equal snapshots = equal data."""
    out = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != ".safety_recording.lock"):
        rel = path.relative_to(root).as_posix()
        if path.suffix == ".parquet":
            out[rel] = pq.read_table(path).to_pydict()
        elif path.suffix == ".json":
            out[rel] = json.loads(path.read_text())
            if rel == durability.COMMIT_FILE:  # byte copies / checksums: the parsed files themselves are compared
                out[rel]["files"] = sorted(out[rel]["files"])
                out[rel]["meta"] = sorted(out[rel]["meta"])
        else:
            out[rel] = path.read_bytes()
    return out


def _assert_same_dataset(a, b):
    sa, sb = _snapshot(a), _snapshot(b)
    assert sorted(sa) == sorted(sb)
    for rel in sa:
        assert sa[rel] == sb[rel], f"{rel} differs"


def _offline_env():
    # offline twice over: the flags, and a Hub address where nothing listens
    return dict(cli_env(), HF_ENDPOINT="http://127.0.0.1:9")


def _record_cmd(root, episodes):
    return [cli("lerobot-safety"), "record", "--env", "thermal_unicycle", "--episodes", str(episodes),
            "--root", str(root), "--seed", str(SETTINGS["seed"]), "--image-size", str(SETTINGS["image_size"]),
            "--max-steps", str(SETTINGS["max_steps"])]


def _summary_episodes(root) -> int:
    out = subprocess.run([cli("lerobot-safety"), "summary", "--root", str(root), "--json"], check=False,
                         env=_offline_env(),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)["episodes"]


def _committed(root) -> int:
    try:
        commit = durability.read_commit(root)
    except (json.JSONDecodeError, OSError):
        return 0
    return commit["episodes"] if commit else 0


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_recording_keeps_its_episodes_and_resumes_to_the_uninterrupted_dataset(tmp_path, sig):
    """A real `lerobot-safety record` subprocess killed at a random point after >= 2 saved episodes."""
    root = tmp_path / "killed"
    proc = subprocess.Popen(_record_cmd(root, 400), env=cli_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while _committed(root) < 2:
            assert proc.poll() is None, "the recording ended before it could be killed"
            assert time.monotonic() < deadline, "no 2 episodes committed in time"
            time.sleep(0.02)
        time.sleep(0.1)  # land anywhere: inside an episode, or while one is being saved
    finally:
        proc.send_signal(sig)
        proc.wait()
    assert proc.returncode == -sig
    k = _summary_episodes(root)  # repairs, offline
    assert k >= 2 and k == _committed(root)
    total = k + 2
    record_dataset(episodes=total, root=root, resume=True, progress=False, **SETTINGS)
    reference = record_dataset(episodes=total, root=tmp_path / "reference", progress=False, **SETTINGS)
    _assert_same_dataset(root, reference)


_KILL_WHILE_SAVING = """
import os, signal, sys
from lerobot_safety.data import durability
from lerobot_safety.data.recording import record_dataset
real = durability.continue_in_new_files
def kill_in_third_save(dataset):
    if dataset.meta.total_episodes == 3:  # LeRobot wrote episode 2 (parquet without footer, info.json) ...
        os.kill(os.getpid(), signal.SIGKILL)  # ... and dies before the files are closed and committed
    real(dataset)
durability.continue_in_new_files = kill_in_third_save
record_dataset(episodes=6, root=sys.argv[1], progress=False, seed=4, image_size=16, max_steps=40)
"""


def test_kill_while_an_episode_is_being_saved_loses_only_that_episode(tmp_path):
    root = tmp_path / "killed_in_save"
    out = subprocess.run([sys.executable, "-c", _KILL_WHILE_SAVING, str(root)], check=False, env=cli_env(),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == -signal.SIGKILL, out.stderr[-3000:]
    with pytest.raises(Exception):  # noqa: B017  (as left: info.json claims 3 episodes, the parquet has no footer)
        pq.read_table(next((root / "data").rglob("file-002.parquet")))
    report = durability.repair_dataset(root)
    assert report.repaired and report.episodes == 2
    assert "data/chunk-000/file-002.parquet" in report.removed and "meta/info.json" in report.restored
    assert summarize_dataset(root)["episodes"] == 2
    record_dataset(episodes=4, root=root, resume=True, progress=False, **SETTINGS)
    _assert_same_dataset(root, record_dataset(episodes=4, root=tmp_path / "reference", progress=False, **SETTINGS))


def test_ctrl_c_while_saving_completes_the_episode_then_stops(tmp_path, monkeypatch):
    """Before: KeyError 'size' and an unfinalised dataset. Now the save completes, then the interrupt arrives."""
    real = durability.continue_in_new_files

    def interrupt_in_second_save(dataset):
        if dataset.meta.total_episodes == 2:
            signal.raise_signal(signal.SIGINT)  # Ctrl-C in the middle of the save
        real(dataset)

    monkeypatch.setattr(durability, "continue_in_new_files", interrupt_in_second_save)
    root = tmp_path / "ctrl_c"
    # Ctrl-C must reach this process however the test runner left SIGINT (ignored, handled or blocked)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    try:
        with pytest.raises(KeyboardInterrupt):
            record_dataset(episodes=5, root=root, progress=False, **SETTINGS)
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
    assert not durability.repair_dataset(root).repaired  # closed cleanly: nothing to repair
    assert summarize_dataset(root)["episodes"] == 2
    monkeypatch.setattr(durability, "continue_in_new_files", real)
    record_dataset(episodes=3, root=root, resume=True, progress=False, **SETTINGS)
    _assert_same_dataset(root, record_dataset(episodes=3, root=tmp_path / "reference", progress=False, **SETTINGS))


@pytest.mark.parametrize("change", [{"seed": 5}, {"policy": "goal"}, {"max_steps": 41}, {"image_size": 24}])
def test_resume_refuses_other_settings_and_names_them(tmp_path, change):
    root = record_dataset(episodes=1, root=tmp_path / "d", progress=False, **SETTINGS)
    before = _snapshot(root)
    name = next(iter(change))
    with pytest.raises(ValueError, match=f"other settings.*{name}: recorded with"):
        record_dataset(episodes=2, root=root, resume=True, progress=False, **{**SETTINGS, **change})
    assert _snapshot(root) == before


def test_repair_refuses_a_damaged_committed_file_and_a_live_recording(tmp_path):
    root = record_dataset(episodes=2, root=tmp_path / "d", progress=False, **SETTINGS)
    data = root / "data" / "chunk-000" / "file-000.parquet"
    (root / "data" / "chunk-000" / "file-009.parquet").write_bytes(b"leftover of a killed episode")
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # same size, other content
    data.write_bytes(bytes(raw))
    with pytest.raises(durability.DatasetRepairError, match="file-000.parquet fails its sha256"):
        durability.repair_dataset(root)
    data.write_bytes(bytes(raw[:-10]))
    with pytest.raises(durability.DatasetRepairError, match="file-000.parquet is missing or has another size"):
        durability.repair_dataset(root)
    live = SafetyDatasetWriter.create(root=tmp_path / "live", repo_id="me/live", fps=10,
                                      image_shapes={"rgb": (4, 4)}, state_names=["x"], action_names=["u"])
    with pytest.raises(durability.DatasetBusyError, match="being recorded by another live process"):
        durability.repair_dataset(tmp_path / "live")
    live.close()
    assert durability.repair_dataset(tmp_path / "live").episodes == 0
    assert not os.path.exists(tmp_path / "live" / "images")
