"""Episode ends: ``observation.terminal`` as recorded, and where LeRobot's windows put it past an episode's end."""

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_safety.data import TERMINAL_KEY, SafetyDatasetWriter
from lerobot_safety.data.episode_ends import ends_of_terminated_episodes
from lerobot_safety.data.recording import record_dataset
from lerobot_safety.envs.thermal_unicycle.env import ThermalUnicycleParams


@pytest.fixture(scope="module")
def ended_dataset(tmp_path_factory):
    """10 random-control Thermal Unicycle episodes of at most 40 steps, with observation.terminal."""
    root = tmp_path_factory.mktemp("ends") / "thermal_terminal"
    return record_dataset(episodes=10, root=root, seed=3, image_size=16, max_steps=40, progress=False,
                          terminal=True)


def _episodes(root):
    ds = LeRobotDataset(f"local/{root.name}", root=root)
    cols = ds.hf_dataset.with_format("numpy", columns=["observation.state", "action", TERMINAL_KEY, "episode_index"])
    state, action = np.stack(list(cols["observation.state"])), np.stack(list(cols["action"]))
    end = np.stack(list(cols[TERMINAL_KEY])).reshape(len(state), -1)[:, 0]
    ep = np.asarray(cols["episode_index"]).reshape(-1)
    return ds, {e: (state[ep == e], action[ep == e], end[ep == e]) for e in np.unique(ep)}


def test_terminal_marks_the_last_frame_of_the_episodes_that_leave_the_square(ended_dataset):
    """Worked from the dynamics: p' = p + dt v (cos theta, sin theta) leaves |p| <= 1 after the last frame
    exactly where the flag is set; episodes cut at max_steps have no flag."""
    p = ThermalUnicycleParams()
    _, episodes = _episodes(ended_dataset)
    terminated = 0
    for state, _action, end in episodes.values():
        assert (end[:-1] == 0).all()
        px, py, theta, v = state[-1]
        leaves = max(abs(px + p.dt * v * np.cos(theta)), abs(py + p.dt * v * np.sin(theta))) > p.half_extent
        assert bool(end[-1]) == leaves
        assert leaves or len(state) == 40
        terminated += leaves
    assert 0 < terminated < len(episodes)  # both kinds of episode end are tested


def test_lerobot_pads_a_window_past_the_end_with_the_last_frame(ended_dataset):
    """The LeRobot behaviour ends_of_terminated_episodes relies on: it fails when LeRobot pads otherwise."""
    _, episodes = _episodes(ended_dataset)
    fps = 20
    skip = 3  # a frame-skipped window: every third frame
    offsets = [i * skip / fps for i in range(6)]
    ds = LeRobotDataset(f"local/{ended_dataset.name}", root=ended_dataset,
                        delta_timestamps={TERMINAL_KEY: offsets, "observation.state": offsets})
    assert ds.fps == fps
    start, checked = 0, set()
    for state, _action, end in episodes.values():
        n = len(state)
        if n < 4:
            start += n
            continue
        checked.add(bool(end[-1]))
        item = ds[start + n - 4]  # 4 frames before the end: real frames at offsets 0 and 3, then padding
        pad = item[f"{TERMINAL_KEY}_is_pad"]
        assert pad.tolist() == [False, False, True, True, True, True]
        torch.testing.assert_close(item[TERMINAL_KEY].reshape(6)[2:], torch.full((4,), float(end[-1])))
        torch.testing.assert_close(item["observation.state"][2:], torch.as_tensor(state[-1]).expand(4, -1))
        found = ends_of_terminated_episodes(item[TERMINAL_KEY].reshape(1, 6), pad[None])[0]
        assert found.tolist() == [False, False, bool(end[-1]), False, False, False]
        start += n
    assert checked == {False, True}


def test_ends_of_terminated_episodes_by_hand():
    pad = torch.tensor([[False, False, True, True], [False, False, False, True], [False] * 4, [False, True, True, True]])
    term = torch.tensor([[0, 0, 1, 1], [0, 0, 0, 0], [0, 0, 0, 1], [0, 1, 1, 1]], dtype=torch.float32)
    expected = [[False, False, True, False], [False] * 4, [False] * 4, [False, True, False, False]]
    assert ends_of_terminated_episodes(term, pad).tolist() == expected
    assert ends_of_terminated_episodes(term[..., None], pad).tolist() == expected
    with pytest.raises(ValueError, match="do not match"):
        ends_of_terminated_episodes(term[:, :3], pad)


def test_writer_requires_the_flag_exactly_where_the_dataset_records_it(tmp_path):
    frame = {"images": {"rgb": np.zeros((8, 8, 3), np.uint8)}, "state": [0.0], "action": [0.0], "failure": 0}
    with SafetyDatasetWriter.create(root=tmp_path / "with", repo_id="me/with", fps=10, image_shapes={"rgb": (8, 8)},
                                    state_names=["x"], action_names=["u"], terminal=True) as writer:
        with pytest.raises(ValueError, match="pass terminal"):
            writer.add_frame(**frame)
        with pytest.raises(ValueError, match="terminal must be 0/1"):
            writer.add_frame(**frame, terminal=0.5)
        writer.add_frame(**frame, terminal=False)
        writer.add_frame(**frame, terminal=True)
        writer.save_episode()
    ds = LeRobotDataset("me/with", root=tmp_path / "with")
    assert [ds[i][TERMINAL_KEY].item() for i in range(2)] == [0.0, 1.0]
    with (SafetyDatasetWriter.create(root=tmp_path / "without", repo_id="me/without", fps=10,
                                     image_shapes={"rgb": (8, 8)}, state_names=["x"], action_names=["u"]) as writer,
          pytest.raises(ValueError, match="no observation.terminal")):
        writer.add_frame(**frame, terminal=True)


def test_a_resumed_recording_keeps_its_terminal_choice(ended_dataset, tmp_path):
    import shutil

    copy = tmp_path / ended_dataset.name
    shutil.copytree(ended_dataset, copy)
    with pytest.raises(ValueError, match="terminal"):
        record_dataset(episodes=12, root=copy, seed=3, image_size=16, max_steps=40, progress=False, resume=True)
    record_dataset(episodes=11, root=copy, seed=3, image_size=16, max_steps=40, progress=False, resume=True,
                   terminal=True)
    assert LeRobotDataset(f"local/{copy.name}", root=copy).num_episodes == 11
