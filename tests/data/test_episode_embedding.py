"""The one-pass image embedding writes exactly the parquet tables LeRobot's per-frame embedding writes."""

import numpy as np
import pyarrow.parquet as pq


def _record(root, image_size=16):
    from lerobot_safety.data.recording import record_dataset

    return record_dataset(episodes=3, root=root, seed=11, image_size=image_size, progress=False)


def test_lerobot_still_embeds_episode_images_through_the_name_we_replace():
    """Fails loudly when LeRobot stops saving episodes through ``dataset_writer.embed_images``."""
    import inspect

    from lerobot.datasets import dataset_writer
    from lerobot.datasets.io_utils import embed_images

    from lerobot_safety.data import episode_embedding

    assert episode_embedding.install()
    assert dataset_writer.embed_images is episode_embedding.embed_images_at_once
    assert episode_embedding.embed_images_at_once.original is embed_images
    source = inspect.getsource(dataset_writer.DatasetWriter._save_episode_data)
    assert "embed_images(" in source, "LeRobot's episode writer no longer calls embed_images: adapt episode_embedding"


def test_one_pass_embedding_writes_the_same_tables_as_lerobot(tmp_path):
    from lerobot.datasets import dataset_writer

    from lerobot_safety.data import episode_embedding

    assert episode_embedding.install()
    calls = []
    fast = episode_embedding.embed_images_at_once

    def counting(dataset):
        calls.append(len(dataset))
        return fast(dataset)

    dataset_writer.embed_images = counting
    try:
        _record(tmp_path / "fast")
    finally:
        dataset_writer.embed_images = fast
    assert len(calls) == 3, "the one-pass embedding should run once per saved episode"
    episode_embedding.uninstall()
    try:
        assert dataset_writer.embed_images is fast.original
        _record(tmp_path / "lerobot")
    finally:
        assert episode_embedding.install()

    ours = sorted(p.relative_to(tmp_path / "fast") for p in (tmp_path / "fast").rglob("*.parquet"))
    theirs = sorted(p.relative_to(tmp_path / "lerobot") for p in (tmp_path / "lerobot").rglob("*.parquet"))
    assert ours == theirs and any(str(p).startswith("data") for p in ours)
    for rel in ours:
        a, b = pq.read_table(tmp_path / "fast" / rel), pq.read_table(tmp_path / "lerobot" / rel)
        assert a.schema.equals(b.schema), rel  # (the schema metadata differs only in the datasets fingerprint)
        assert a.equals(b), rel
    data_file = next(rel for rel in ours if rel.parts[0] == "data")
    first = pq.read_table(tmp_path / "fast" / data_file)["observation.images.rgb"][0].as_py()
    assert first["bytes"][:8] == b"\x89PNG\r\n\x1a\n", "image bytes must be embedded in the table, not paths"


def test_views_with_an_index_mapping_go_to_lerobots_embedding(tmp_path):
    import datasets
    from PIL import Image

    from lerobot_safety.data import episode_embedding

    assert episode_embedding.install()
    paths = []
    for i in range(4):
        path = tmp_path / f"{i}.png"
        Image.fromarray(np.full((4, 4, 3), 60 * i, dtype=np.uint8)).save(path)
        paths.append(str(path))
    ds = datasets.Dataset.from_dict({"img": paths, "i": list(range(4))},
                                    features=datasets.Features({"img": datasets.Image(), "i": datasets.Value("int64")}))
    view = ds.select([3, 1])
    out = episode_embedding.embed_images_at_once(view)
    assert out["i"] == [3, 1]
    whole = episode_embedding.embed_images_at_once(ds).with_format("arrow")[:]
    reference = episode_embedding.embed_images_at_once.original(ds).with_format("arrow")[:]
    assert whole.equals(reference)
    assert whole["img"][2].as_py()["bytes"] == open(paths[2], "rb").read()
    assert whole["img"][2].as_py()["path"] == reference["img"][2].as_py()["path"]


def test_switch_turns_it_off(monkeypatch):
    from lerobot.datasets import dataset_writer

    from lerobot_safety.data import episode_embedding

    episode_embedding.uninstall()
    monkeypatch.setenv(episode_embedding.ENV_SWITCH, "0")
    try:
        assert not episode_embedding.install()
        assert dataset_writer.embed_images is episode_embedding.embed_images_at_once.original
    finally:
        monkeypatch.delenv(episode_embedding.ENV_SWITCH)
        assert episode_embedding.install()
