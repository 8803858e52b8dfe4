"""``lerobot-safety label``: the typed image rule (worked by hand, and exactly the Wax Melting env's own rule),
and labelling a dataset recorded by the stock ``lerobot-record`` into a new, valid safety dataset whose labels
are the env's own, frame by frame, with the source untouched; bad rules and paths are clear errors that
leave nothing on disk."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from lerobot_safety.cli import main as cli_main
from lerobot_safety.data.labelling import ImageRule
from lerobot_safety.envs.wax_melting import ENV_SPEC, WaxMeltingGymEnv, ir_roi_mean, label_rule, wax_roi

IR = "observation.images.ir"


# ---------------------------------------------------------------------------------------------- the rule
def test_image_rule_roi_statistics_and_threshold_by_hand():
    # 4 rows x 8 columns; pixel centres at x = (c + 0.5) / 8, y = (r + 0.5) / 4
    rule = ImageRule(key=IR, roi=(0.25, 0.5, 0.75, 1.0), threshold=0.5, quantity="q")
    expected = np.zeros((4, 8), dtype=bool)
    expected[2:4, 2:6] = True  # x centres 0.3125..0.6875 (columns 2-5), y centres 0.625, 0.875 (rows 2-3)
    np.testing.assert_array_equal(rule.mask(4, 8), expected)
    # a centre exactly on the boundary is inside: 4 columns, x1 = 0.625 = (2 + 0.5) / 4
    np.testing.assert_array_equal(ImageRule(key=IR, roi=(0.0, 0.0, 0.625, 1.0), threshold=0.5).mask(1, 4),
                                  [[True, True, True, False]])
    img = np.zeros((4, 8, 3), dtype=np.uint8)
    img[2:4, 2:6, 0] = 255  # red in the ROI only: grey = 85 there
    img[3, 5, 1] = 51  # one green pixel in the ROI
    assert rule.value(img) == pytest.approx((8 * 85 + 17) / 8 / 255, abs=1e-15)
    assert ImageRule(key=IR, roi=rule.roi, threshold=0.5, channel=1).value(img) == pytest.approx(51 / 8 / 255)
    assert ImageRule(key=IR, roi=rule.roi, threshold=0.5, channel=0, statistic="max").value(img) == 1.0
    failure, quantity = ImageRule(key=IR, roi=rule.roi, threshold=85 / 255, channel=0).apply([img, img // 3])
    assert failure.tolist() == [True, False] and quantity.tolist() == [1.0, 85 / 255]  # strictly above
    assert rule.value(img[..., 0]) == 1.0  # HxW frames: the single channel


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"roi": (0.2, 0.2, 1.2, 0.8)}, "outside the image"),
    ({"roi": (-0.1, 0.2, 0.5, 0.8)}, "outside the image"),
    ({"roi": (0.5, 0.2, 0.5, 0.8)}, "empty"),
    ({"roi": (0.2, 0.9, 0.8, 0.1)}, "empty"),
    ({"roi": (0.2, 0.2, 0.8)}, "4 finite numbers"),
    ({"threshold": math.nan}, "threshold"),
    ({"threshold": 1.5}, "threshold"),
    ({"statistic": "median"}, "statistic"),
    ({"channel": -1}, "channel"),
    ({"key": ""}, "key"),
])
def test_bad_rules_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ImageRule(**{"key": IR, "roi": (0.3, 0.3, 0.7, 0.7), "threshold": 0.75, **kwargs})


def test_rule_against_features_names_the_problem():
    rule = ImageRule(key=IR, roi=(0.3, 0.3, 0.7, 0.7), threshold=0.75, channel=2)
    image = {"dtype": "image", "shape": (16, 16, 3), "names": ["height", "width", "channels"]}
    rule.check_features({IR: image})
    with pytest.raises(ValueError, match=r"does not have.*observation.images.rgb"):
        rule.check_features({"observation.images.rgb": image})
    with pytest.raises(ValueError, match="channel 2 does not exist"):
        rule.check_features({IR: {**image, "shape": (16, 16, 1)}})
    with pytest.raises(ValueError, match="no pixel centre"):  # a 2x2 image has centres at 0.25 and 0.75 only
        rule.check_features({IR: {**image, "shape": (2, 2, 3)}})
    with pytest.raises(ValueError, match="not an image stream"):
        rule.check_features({IR: {"dtype": "float32", "shape": (3,)}})


def test_the_wax_rule_is_exactly_the_envs_label_rule():
    rule = ENV_SPEC.safety.image_rule
    assert (rule.key, rule.threshold, rule.quantity) == (IR, ENV_SPEC.safety.threshold, ENV_SPEC.safety.quantity)
    for size in range(16, 257):  # the same pixels at every image size
        np.testing.assert_array_equal(rule.mask(size, size), wax_roi(size), err_msg=str(size))
    env = WaxMeltingGymEnv(image_size=24)
    try:
        frames, labels, means = [], [], []
        for temperature in np.linspace(60.0, 80.0, 81):  # around 72 C on a 0.25 C grid
            ir = env.set_state(float(temperature))["pixels"]["ir"]
            frames.append(ir)
            labels.append(label_rule(ir, wax_roi(24)))
            means.append(ir_roi_mean(ir, wax_roi(24)))
        failure, quantity = rule.apply(frames)
    finally:
        env.close()
    assert failure.tolist() == labels and any(labels) and not all(labels)
    assert quantity.tolist() == means  # the same arithmetic: equal, not just close


# ---------------------------------------------------------------------------------------------- datasets
def _tree_digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _uint8(image) -> np.ndarray:
    return (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def stock_recording(tmp_path_factory):
    """2 real-time episodes (1 s at 15 fps, 16 px) recorded by LeRobot's own ``record()`` with the scripted hold
    operator from the data reset. Seed 150: episode 0 starts at 71.9 C on the plate, so holding overheats it
    after 2 frames; episode 1 starts at 46 C (safe). A spy on the robot keeps, for every observation it hands
    to the record loop, the IR frame and the env's own ``unsafe`` / ``ir_mean``."""
    from lerobot.configs.dataset import DatasetRecordConfig
    from lerobot.scripts.lerobot_record import RecordConfig, record

    from lerobot_safety.robots.wax_melting_sim.config_wax_melting_sim import WaxMeltingSimConfig
    from lerobot_safety.robots.wax_melting_sim.wax_melting_sim import WaxMeltingSim
    from lerobot_safety.teleoperators.wax_scripted_teleop.config_wax_scripted_teleop import (
        WaxScriptedTeleopConfig,
    )

    tmp = tmp_path_factory.mktemp("label")
    fps, seconds, seed = 15, 1.0, 150
    seen: list[tuple[np.ndarray, bool, float]] = []
    original = WaxMeltingSim.get_observation

    def spy(self):
        obs = original(self)
        status = self.env.rollout_history()[-1]  # the state this observation shows
        seen.append((obs["ir"].copy(), bool(status["unsafe"]), float(status["ir_mean"])))
        return obs

    cfg = RecordConfig(
        robot=WaxMeltingSimConfig(id="sim_label", image_size=16, episode_steps=int(fps * seconds), seed=seed,
                                  init_distribution="data", calibration_dir=tmp / "calibration"),
        teleop=WaxScriptedTeleopConfig(robot_id="sim_label", mode="hold", seed=seed,
                                       calibration_dir=tmp / "calibration"),
        dataset=DatasetRecordConfig(repo_id="local/wax_stock", root=tmp / "wax_stock", single_task="hold the pan",
                                    fps=fps, episode_time_s=seconds, reset_time_s=0, num_episodes=2, video=False,
                                    push_to_hub=False),
        play_sounds=False,
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(WaxMeltingSim, "get_observation", spy)
        record(cfg)
    return tmp / "wax_stock", seen


def test_label_a_stock_recording_with_the_envs_rule(stock_recording, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_safety.data.recording import summarize_dataset
    from lerobot_safety.data.schema import ENV_STATE_KEY, FAILURE_KEY, check_safety_dataset_features

    source, seen = stock_recording
    src = LeRobotDataset("local/wax_stock", root=source)
    assert src.num_episodes == 2 and FAILURE_KEY not in src.features  # LeRobot records no labels
    assert len(seen) == src.num_frames  # one observation per recorded frame (no reset period)
    before = _tree_digest(source)
    out = tmp_path / "wax_labelled"
    assert cli_main(["label", "--source", str(source), "--source-repo-id", "local/wax_stock", "--out", str(out),
                     "--env", "wax_melting"]) == 0
    printed = capsys.readouterr().out
    assert _tree_digest(source) == before  # the source is byte-identical
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wax_labelled"]  # no temporary folder left

    dst = LeRobotDataset("local/wax_labelled", root=out)
    check_safety_dataset_features(dst.features, required_modalities=("rgb", "ir"))
    assert set(dst.features) == set(src.features) | {FAILURE_KEY, ENV_STATE_KEY}
    assert dst.features[FAILURE_KEY]["shape"] == (1,) and dst.features[FAILURE_KEY]["dtype"] == "float32"
    assert dst.features[ENV_STATE_KEY]["names"] == ["ir_mean"]
    assert (dst.num_episodes, dst.num_frames, dst.fps) == (src.num_episodes, src.num_frames, src.fps)
    assert dst.meta.robot_type == "wax_melting_sim" and list(dst.meta.tasks.index) == ["hold the pan"]
    for ep in range(2):
        for key in ("dataset_from_index", "dataset_to_index"):
            assert dst.meta.episodes[ep][key] == src.meta.episodes[ep][key]
    roi = wax_roi(16)
    labels, episodes = [], []
    for i in range(src.num_frames):
        a, b = src[i], dst[i]
        for key in src.features:
            assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), (i, key)  # every feature, exactly
        ir = _uint8(b[IR])
        np.testing.assert_array_equal(ir, seen[i][0])  # frame i is the observation the env showed
        failure = bool(b[FAILURE_KEY].item())
        assert failure == label_rule(ir, roi) == seen[i][1]  # the env's own rule and its own label
        assert b[ENV_STATE_KEY].item() == pytest.approx(ir_roi_mean(ir, roi), abs=1e-7)
        assert b[ENV_STATE_KEY].item() == pytest.approx(seen[i][2], abs=1e-7)
        labels.append(failure)
        episodes.append(int(b["episode_index"]))
    assert any(labels) and not all(labels)  # both classes: the equality is not trivial
    summary = summarize_dataset(out)
    # (real time: on a loaded machine an episode records fewer frames and the robot's episodes shift)
    unsafe_episodes = len({e for e, f in zip(episodes, labels, strict=True) if f})
    assert summary["frames"] == src.num_frames and summary["episodes_with_failure"] == unsafe_episodes
    assert summary["unsafe_frame_fraction"] == pytest.approx(np.mean(labels))
    assert f"{summary['episodes_with_failure']}/2" in printed and "unsafe frames" in printed

    # an existing --out is an error (exit 2) and stays as it was; --overwrite replaces it
    listing = _tree_digest(out)
    assert cli_main(["label", "--source", str(source), "--out", str(out), "--env", "wax_melting"]) == 2
    assert "--overwrite" in capsys.readouterr().err and _tree_digest(out) == listing
    assert cli_main(["label", "--source", str(source), "--out", str(out), "--key", IR, "--roi", "0,0,1,1",
                     "--threshold", "0.5", "--channel", "0", "--quantity", "ir_frame_mean", "--overwrite"]) == 0
    relabelled = LeRobotDataset("local/wax_labelled", root=out)
    assert relabelled.features[ENV_STATE_KEY]["names"] == ["ir_frame_mean"]
    frame = relabelled[0]
    assert frame[ENV_STATE_KEY].item() == pytest.approx(_uint8(frame[IR])[..., 0].mean() / 255, abs=1e-7)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wax_labelled"]
    assert _tree_digest(source) == before


@pytest.mark.parametrize(("rule", "message"), [
    (["--key", "observation.images.thermal", "--roi", "0.3,0.3,0.7,0.7", "--threshold", "0.75"],
     "observation.images.thermal"),
    (["--key", IR, "--roi", "0.3,0.3,1.7,0.7", "--threshold", "0.75"], "outside the image"),
    (["--key", IR, "--roi", "0.5,0.3,0.5,0.7", "--threshold", "0.75"], "empty"),
    (["--key", IR, "--roi", "0.3,0.3,0.7", "--threshold", "0.75"], "--roi expects 4"),
    (["--key", IR, "--roi", "0.3,0.3,0.7,0.7", "--threshold", "nan"], "threshold"),
    (["--key", IR, "--roi", "0.3,0.3,0.7,0.7", "--threshold", "0.75", "--channel", "3"], "channel 3"),
    (["--key", IR, "--roi", "0.3,0.3,0.7,0.7"], "missing --threshold"),
    (["--env", "wax_melting", "--threshold", "0.5"], "either --env"),
    (["--env", "thermal_unicycle"], "no image rule"),
])
def test_bad_rules_through_the_cli_exit_2_and_leave_nothing(stock_recording, tmp_path, capsys, rule, message):
    source, _ = stock_recording
    before = _tree_digest(source)
    out = tmp_path / "out"
    assert cli_main(["label", "--source", str(source), "--out", str(out), *rule]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert list(tmp_path.iterdir()) == []  # no output, no temporary folder
    assert _tree_digest(source) == before


def test_out_inside_the_source_or_a_foreign_folder_is_refused(stock_recording, tmp_path, capsys):
    source, _ = stock_recording
    before = _tree_digest(source)
    args = ["--env", "wax_melting"]
    assert cli_main(["label", "--source", str(source), "--out", str(source / "labelled"), *args]) == 2
    assert cli_main(["label", "--source", str(source), "--out", str(source), *args]) == 2
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.txt").write_text("keep me")
    assert cli_main(["label", "--source", str(source), "--out", str(foreign), "--overwrite", *args]) == 2
    assert "refusing to touch it" in capsys.readouterr().err
    assert (foreign / "todo.txt").read_text() == "keep me" and _tree_digest(source) == before


def test_a_failure_while_writing_leaves_no_output(stock_recording, tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_safety.data.labelling import label_dataset

    source, _ = stock_recording
    calls = []

    def failing_save(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return original(self, *args, **kwargs)

    original = LeRobotDataset.save_episode
    monkeypatch.setattr(LeRobotDataset, "save_episode", failing_save)
    with pytest.raises(OSError, match="disk full"):
        label_dataset(source, tmp_path / "out", ENV_SPEC.safety.image_rule, progress=False)
    assert len(calls) == 2 and list(tmp_path.iterdir()) == []  # the first saved episode went with the rest


def test_a_video_source_is_decoded_into_png_frames(tmp_path):
    """A video stream is decoded (what its codec kept) and stored as PNG frames; the labels are the rule on the
    decoded frames, and the other features are copied exactly."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_safety.data.labelling import label_dataset
    from lerobot_safety.data.schema import ENV_STATE_KEY, FAILURE_KEY

    features = {IR: {"dtype": "video", "shape": (16, 16, 3), "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
                "action": {"dtype": "float32", "shape": (1,), "names": ["u"]}}
    src = LeRobotDataset.create("local/video_src", fps=10, features=features, root=tmp_path / "src", use_videos=True,
                                rgb_encoder=RGBEncoderConfig(vcodec="h264"))  # (SVT-AV1 needs >= 64 px)
    levels = [[20, 60, 230, 240], [250, 30, 10]]  # uniform grey frames: bright = unsafe
    for ep, episode in enumerate(levels):
        for t, level in enumerate(episode):
            src.add_frame({IR: np.full((16, 16, 3), level, dtype=np.uint8),
                           "observation.state": np.array([ep, t], dtype=np.float32),
                           "action": np.array([level / 255], dtype=np.float32), "task": f"task {ep}"})
        src.save_episode()
    src.finalize()
    rule = ImageRule(key=IR, roi=(0.25, 0.25, 0.75, 0.75), threshold=0.5)
    out = label_dataset(tmp_path / "src", tmp_path / "out", rule, progress=False)
    dst = LeRobotDataset("local/out", root=out)
    decoded = LeRobotDataset("local/video_src", root=tmp_path / "src", video_backend="pyav", return_uint8=True)
    assert dst.features[IR]["dtype"] == "image" and dst.meta.video_keys == []
    assert [dst.meta.tasks.index[int(dst[i]["task_index"])] for i in (0, 4)] == ["task 0", "task 1"]
    failures, flat = [], [level for episode in levels for level in episode]
    for i in range(7):
        frame = _uint8(dst[i][IR])
        np.testing.assert_array_equal(frame, decoded[i][IR].permute(1, 2, 0).numpy())
        assert np.abs(frame.astype(int) - np.full((16, 16, 3), flat[i])).max() <= 3  # codec loss
        for key in ("observation.state", "action", "episode_index", "frame_index"):
            assert np.array_equal(np.asarray(dst[i][key]), np.asarray(decoded[i][key]))
        assert dst[i][ENV_STATE_KEY].item() == pytest.approx(frame[4:12, 4:12].mean() / 255, abs=1e-7)
        failures.append(bool(dst[i][FAILURE_KEY].item()))
    assert failures == [False, False, True, True, True, False, False]
