"""Safety datasets: schema through the stock LeRobotDataset, labels, determinism, interruption safety."""

import json

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_safety.data import SafetyDatasetWriter, check_safety_dataset_features
from lerobot_safety.data.recording import record_dataset, summarize_dataset
from lerobot_safety.data.writer import prepare_root

EXPECTED = {
    "observation.images.rgb": ("image", (16, 16, 3)),
    "observation.images.ir": ("image", (16, 16, 3)),
    "observation.state": ("float32", (4,)),
    "action": ("float32", (2,)),
    "observation.environment_state": ("float32", (1,)),
    "observation.failure": ("float32", (1,)),
}


def _columns(root):
    ds = LeRobotDataset(f"local/{root.name}", root=root)
    keys = ["observation.state", "action", "observation.environment_state", "observation.failure", "episode_index"]
    cols = ds.hf_dataset.with_format("numpy", columns=keys)
    n = len(cols)
    out = {k: np.asarray(np.stack(list(cols[k]))).reshape(n, -1) for k in keys}
    out["episode_index"] = out["episode_index"][:, 0]
    return ds, out


def test_schema_reloads_through_stock_lerobot_dataset(tiny_unicycle_dataset):
    ds, cols = _columns(tiny_unicycle_dataset)
    assert ds.num_episodes == 8
    for key, (dtype, shape) in EXPECTED.items():
        assert ds.features[key]["dtype"] == dtype, key
        assert tuple(ds.features[key]["shape"]) == shape, key
    assert ds.features["observation.state"]["names"] == ["px", "py", "theta", "v"]
    assert ds.features["action"]["names"] == ["omega", "a"]
    assert ds.features["observation.environment_state"]["names"] == ["heat"]
    item = ds[3]
    assert item["observation.images.rgb"].shape == (3, 16, 16)
    assert item["observation.images.ir"].dtype == torch.float32
    # IR is grey, stored with 3 identical channels
    ir = item["observation.images.ir"]
    assert torch.equal(ir[0], ir[1]) and torch.equal(ir[1], ir[2])


def test_failure_label_equals_heat_above_threshold_on_every_frame(tiny_unicycle_dataset):
    _, cols = _columns(tiny_unicycle_dataset)
    heat = cols["observation.environment_state"][:, 0]
    failure = cols["observation.failure"][:, 0]
    np.testing.assert_array_equal(failure, (heat > 0.8).astype(np.float32))
    assert 0 < failure.mean() < 1, "the tiny dataset should contain both safe and unsafe frames"
    # the applied actions respect the control bounds; the state never contains the heat
    assert np.all(np.abs(cols["action"][:, 0]) <= 1.1 + 1e-6) and np.all(np.abs(cols["action"][:, 1]) <= 2 + 1e-6)
    assert cols["observation.state"].shape[1] == 4


def test_state_and_labels_follow_the_dynamics(tiny_unicycle_dataset):
    """Consecutive frames of an episode obey x_{t+1} = f(x_t, a_t) (state + privileged heat)."""
    from lerobot_safety.envs.thermal_unicycle import dynamics_step

    _, cols = _columns(tiny_unicycle_dataset)
    full = np.column_stack([cols["observation.state"], cols["observation.environment_state"]]).astype(np.float64)
    same_ep = cols["episode_index"][1:] == cols["episode_index"][:-1]
    pred = dynamics_step(full[:-1][same_ep], cols["action"][:-1][same_ep])
    np.testing.assert_allclose(pred[:, [0, 1, 3, 4]], full[1:][same_ep][:, [0, 1, 3, 4]], atol=1e-5)


def test_same_seed_same_data_and_different_seed_differs(tmp_path):
    a = record_dataset(episodes=3, root=tmp_path / "a", seed=11, image_size=16, progress=False)
    b = record_dataset(episodes=3, root=tmp_path / "b", seed=11, image_size=16, progress=False)
    c = record_dataset(episodes=3, root=tmp_path / "c", seed=12, image_size=16, progress=False)
    (_, ca), (_, cb), (_, cc) = _columns(a), _columns(b), _columns(c)
    for key in ca:
        np.testing.assert_array_equal(ca[key], cb[key])
    assert ca["observation.state"].shape != cc["observation.state"].shape or not np.array_equal(
        ca["observation.state"], cc["observation.state"]
    )
    da, db = LeRobotDataset("local/a", root=a), LeRobotDataset("local/b", root=b)
    assert torch.equal(da[5]["observation.images.rgb"], db[5]["observation.images.rgb"])


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, RuntimeError])
def test_interrupted_recording_keeps_completed_episodes_and_resumes_identically(tmp_path, interrupt):
    def stop_after_two(ep):
        if ep == 1:
            raise interrupt("simulated interruption")

    root = tmp_path / "interrupted"
    with pytest.raises(interrupt):
        record_dataset(episodes=4, root=root, seed=5, image_size=16, progress=False, after_episode=stop_after_two)
    ds = LeRobotDataset("local/interrupted", root=root)
    assert ds.num_episodes == 2  # episodes 0 and 1 were saved before the interruption
    _ = ds[len(ds) - 1]  # loads end to end

    record_dataset(episodes=4, root=root, seed=5, image_size=16, progress=False, resume=True)
    ref = record_dataset(episodes=4, root=tmp_path / "ref", seed=5, image_size=16, progress=False)
    (_, resumed), (_, reference) = _columns(root), _columns(ref)
    for key in reference:
        np.testing.assert_array_equal(resumed[key], reference[key])


def test_existing_root_needs_overwrite_or_resume(tmp_path, tiny_unicycle_dataset):
    with pytest.raises(FileExistsError, match="--overwrite"):
        prepare_root(tiny_unicycle_dataset)
    other = tmp_path / "not_a_dataset"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    for kwargs in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(FileExistsError, match="not a LeRobot dataset"):
            record_dataset(episodes=1, root=other, image_size=16, progress=False, **kwargs)
    assert (other / "precious.txt").read_text() == "keep me"
    root = record_dataset(episodes=1, root=tmp_path / "o", seed=1, image_size=16, progress=False)
    record_dataset(episodes=2, root=root, seed=1, image_size=16, progress=False, overwrite=True)
    assert LeRobotDataset("local/o", root=root).num_episodes == 2


def test_writer_records_any_subset_of_streams_and_validates(tmp_path):
    root = tmp_path / "real_robot"
    with SafetyDatasetWriter.create(
        root=root, repo_id="me/pour", fps=15, image_shapes={"rgb": (8, 8), "tactile": (8, 8)},
        state_names=["x", "y", "z"], action_names=["dx", "dy", "dz"],
    ) as writer:
        for t in range(3):
            writer.add_frame(
                images={"rgb": np.full((8, 8, 3), t, np.uint8), "tactile": np.full((8, 8), 9, np.uint8)},
                state=[0, 0, t], action=[1, 0, 0], failure=t == 2, task="pour",
            )
        with pytest.raises(ValueError, match="shape"):
            writer.add_frame(images={"rgb": np.zeros((4, 4, 3), np.uint8), "tactile": np.zeros((8, 8), np.uint8)},
                             state=[0, 0, 0], action=[0, 0, 0], failure=0)
        with pytest.raises(ValueError, match="image streams"):
            writer.add_frame(images={"rgb": np.zeros((8, 8, 3), np.uint8)}, state=[0, 0, 0], action=[0, 0, 0],
                             failure=0)
        with pytest.raises(ValueError, match="NaN"):
            writer.add_frame(images={"rgb": np.zeros((8, 8, 3), np.uint8), "tactile": np.zeros((8, 8), np.uint8)},
                             state=[np.nan, 0, 0], action=[0, 0, 0], failure=0)
        with pytest.raises(ValueError, match="failure must be 0/1"):
            writer.add_frame(images={"rgb": np.zeros((8, 8, 3), np.uint8), "tactile": np.zeros((8, 8), np.uint8)},
                             state=[0, 0, 0], action=[0, 0, 0], failure=0.5)
        writer.save_episode()
    ds = LeRobotDataset("me/pour", root=root)
    assert ds.num_episodes == 1 and ds.num_frames == 3
    assert "observation.images.tactile" in ds.features and "observation.images.ir" not in ds.features
    assert ds[2]["observation.failure"].item() == 1.0
    assert torch.allclose(ds[0]["observation.images.tactile"], torch.full((3, 8, 8), 9 / 255))


def test_dataset_without_labels_is_rejected_clearly():
    with pytest.raises(ValueError, match="observation.failure"):
        check_safety_dataset_features({"observation.state": {}, "action": {}})
    with pytest.raises(ValueError, match="no image stream"):
        check_safety_dataset_features(
            {"observation.state": {}, "action": {}, "observation.failure": {}, "observation.images.rgb": {}},
            required_modalities=["ir"],
        )


def test_summary(tiny_unicycle_dataset):
    summary = summarize_dataset(tiny_unicycle_dataset)
    assert summary["episodes"] == 8
    _, cols = _columns(tiny_unicycle_dataset)
    assert summary["frames"] == len(cols["episode_index"])
    assert summary["unsafe_frame_fraction"] == pytest.approx(cols["observation.failure"].mean())
    meta = json.loads((tiny_unicycle_dataset / "meta" / "safety_recording.json").read_text())
    assert meta["seed"] == 7 and meta["episodes"] == 8


@pytest.mark.parametrize("episodes", [None, [1, 4, 6]])
@pytest.mark.parametrize("cache_mb", ["0", "64"])
def test_grouped_window_queries_return_exactly_lerobots_windows(tiny_unicycle_dataset, episodes, cache_mb,
                                                                monkeypatch):
    """The installed grouped query gives the same tensors as LeRobot's per-key query, with fewer decodes,
    for windows that share indices (world models), mixed windows (diffusion: 1 obs frame, 16 actions),
    padding at episode ends and episode-filtered datasets (relative indices), with and without the frame
    cache."""
    from lerobot.datasets.dataset_reader import DatasetReader

    from lerobot_safety.data import window_queries

    monkeypatch.setenv(window_queries.CACHE_SWITCH, cache_mb)

    assert window_queries.install() and DatasetReader._query_hf_dataset is window_queries.grouped_query_hf_dataset
    keys = list(EXPECTED)
    fps = LeRobotDataset(f"local/{tiny_unicycle_dataset.name}", root=tiny_unicycle_dataset).fps
    same = {k: [i / fps for i in range(6)] for k in keys}
    mixed = {**{k: [0.0] for k in keys if k != "action"}, "action": [i / fps for i in range(-1, 5)]}
    for deltas in (same, mixed):
        ds = LeRobotDataset(f"local/{tiny_unicycle_dataset.name}", root=tiny_unicycle_dataset,
                            delta_timestamps=deltas, episodes=episodes)
        picks = [0, 1, len(ds) // 2, len(ds) - 2, len(ds) - 1]
        grouped = [ds[i] for i in picks]
        decodes = _count_image_decodes(lambda ds=ds, i=picks[2]: ds[i])
        window_queries.uninstall()
        try:
            original = [ds[i] for i in picks]
            original_decodes = _count_image_decodes(lambda ds=ds, i=picks[2]: ds[i])
        finally:
            window_queries.install()
        for a, b in zip(grouped, original, strict=True):
            assert a.keys() == b.keys()
            for k in a:
                if isinstance(a[k], torch.Tensor):
                    assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
                else:
                    assert a[k] == b[k], k
        assert decodes < original_decodes
        if deltas is same and cache_mb == "0":  # 2 image columns: 6 frames each + the current row, nothing more
            assert decodes == 2 * 6 + 2
        elif deltas is same:  # picks[2]'s window was decoded above: only LeRobot's current row is decoded again
            assert decodes == 2


def _count_image_decodes(fn) -> int:
    from unittest import mock

    from datasets.features.image import Image

    real = Image.decode_example
    calls = []

    def counting(self, *args, **kwargs):
        calls.append(1)
        return real(self, *args, **kwargs)

    with mock.patch.object(Image, "decode_example", counting):
        fn()
    return len(calls)


def test_frame_cache_decodes_each_frame_once_within_its_budget(tiny_unicycle_dataset, monkeypatch):
    """Overlapping windows decode each image frame once; over the byte budget, frames are decoded each time;
    the windows equal LeRobot's either way, and a reloaded dataset gets a new cache."""
    from lerobot_safety.data import window_queries

    assert window_queries.install()
    keys = list(EXPECTED)
    fps = LeRobotDataset(f"local/{tiny_unicycle_dataset.name}", root=tiny_unicycle_dataset).fps
    deltas = {k: [i / fps for i in range(4)] for k in keys}

    def windows(cache_mb):
        monkeypatch.setenv(window_queries.CACHE_SWITCH, cache_mb)
        ds = LeRobotDataset(f"local/{tiny_unicycle_dataset.name}", root=tiny_unicycle_dataset,
                            delta_timestamps=deltas, episodes=[0])
        n = len(ds)
        decodes = _count_image_decodes(lambda: [ds[i] for i in range(n)])
        return ds, [ds[i] for i in range(n)], decodes, n

    ds, cached, decodes, n = windows("64")
    # every frame of the episode once per image column, plus LeRobot's current-row fetch (2 per item)
    assert decodes == 2 * n + 2 * n
    cache = ds.reader._lerobot_safety_frame_cache
    assert len(cache.frames) == 2 * n and cache.used == 2 * n * 3 * 16 * 16 * 4
    frame_bytes = 3 * 16 * 16 * 4
    tight_ds, tight, tight_decodes, _ = windows(str(5 * frame_bytes / 2**20))  # room for 5 frames only
    tight_cache = tight_ds.reader._lerobot_safety_frame_cache
    assert 0 < len(tight_cache.frames) <= 5 and tight_cache.used == len(tight_cache.frames) * frame_bytes
    _, plain, plain_decodes, _ = windows("0")
    assert plain_decodes == 2 * 4 * n + 2 * n and decodes < tight_decodes < plain_decodes
    for a, b, c in zip(cached, tight, plain, strict=True):
        for k in keys:
            assert torch.equal(a[k], c[k]) and torch.equal(b[k], c[k]), k
    # the other columns' rows are kept too: every frame's once, and a second pass fetches none of them
    assert sorted(cache.other_rows) == list(range(n)) and cache.other_used > 0
    fetched_rows = []

    class CountingRows:
        column_names = cache.others.column_names

        def __getitem__(self, rows, real=cache.others):
            fetched_rows.extend(rows)
            return real[rows]

    cache.others = CountingRows()
    again = [ds[i] for i in range(n)]
    assert fetched_rows == []
    # the handed-out windows are copies: changing one leaves the cache (and the next window) intact
    cached[0]["observation.images.rgb"].zero_()
    again[0]["observation.state"].zero_()
    assert torch.equal(ds[0]["observation.images.rgb"], plain[0]["observation.images.rgb"])
    assert torch.equal(ds[0]["observation.state"], plain[0]["observation.state"])
    assert not torch.equal(plain[0]["observation.state"], torch.zeros_like(plain[0]["observation.state"]))
    monkeypatch.setenv(window_queries.CACHE_SWITCH, "64")
    ds.reader.hf_dataset = ds.reader._load_hf_dataset()
    assert torch.equal(ds[1]["observation.images.ir"], plain[1]["observation.images.ir"])
    assert ds.reader._lerobot_safety_frame_cache is not cache
