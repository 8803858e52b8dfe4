"""Rice Pouring: the rice model against hand-worked geometry, spill / no spill by tilt and fill, RGB blind to the
fill before a spill while tactile is not, the spill label against a pixel count on recorded episodes, and
closed-loop evaluation with the scripted pour."""

from __future__ import annotations

import json
import math
import subprocess

import gymnasium as gym
import numpy as np
import pytest
from conftest import cli, cli_env

from lerobot_safety.envs.rice_pouring import (
    DEFAULT_RICE,
    POUR_ANGLE,
    RICE_POURING_GYM_ID,
    BottleModel,
    RiceOperator,
    RicePouringEnv,
    RicePouringGymEnv,
    finger_load,
    gripper_command,
    render_tactile,
    visible_grains,
)
from lerobot_safety.envs.rice_pouring.grains import clip_below, polygon_area, polygon_centroid
from lerobot_safety.envs.rice_pouring.tactile import DEFAULT_TACTILE

IMG = 16
R = DEFAULT_RICE
G = 9.81
# Interior section (hand-worked from the defaults): body 0.036 x 0.11, shoulder trapezoid (0.036 + 0.024) / 2 x 0.015,
# neck 0.024 x 0.02.
BODY, TOTAL = 0.036 * 0.11, 0.036 * 0.11 + 0.030 * 0.015 + 0.024 * 0.020


@pytest.fixture(scope="module")
def env():
    return RicePouringGymEnv(image_size=IMG, episode_length=200)


# ---------------------------------------------------------------------------------------------- rice model
def test_bottle_geometry_by_hand():
    model = BottleModel(R)
    assert polygon_area(R.profile()) == pytest.approx(TOTAL)
    assert R.full_area == pytest.approx(0.93 * TOTAL)
    # upright, a content that fits in the body is a rectangle: level = A / width, centre of mass at half of it
    area = 0.5 * BODY
    st = model.state(0.0, area)
    assert st.level == pytest.approx(area / 0.036, abs=2e-4)
    assert st.centroid == pytest.approx([0.0, area / 0.036 / 2], abs=2e-4)
    assert st.head == 0.0
    # lying flat (90 degrees, mouth side down) it keeps only what lies beyond the lip, s > 0.012: the body strip
    # 0.006 x 0.11 and the shoulder triangle 0.006 x 0.015 / 2 (2 %: the tables' trapezoid rule across the width
    # jump where the neck's walls lie level)
    assert model.retained(math.pi / 2) == pytest.approx(0.006 * 0.11 + 0.5 * 0.006 * 0.015, rel=0.02)
    # the tables agree with a direct polygon clip (area and centre of mass) at any tilt
    for theta in np.radians([20.0, 55.0, 100.0, 150.0]):
        area = 0.6 * R.full_area
        st = model.state(theta, area)
        part = clip_below(R.profile(), theta, st.level)
        assert polygon_area(part) == pytest.approx(area, rel=0.01)
        np.testing.assert_allclose(st.centroid, polygon_centroid(part), atol=2e-4)


def test_pour_angle_and_weir_outflow_by_hand():
    model = BottleModel(R)
    pour = model.pour_angle
    assert math.degrees(pour) == pytest.approx(POUR_ANGLE) and 40.0 < POUR_ANGLE < 55.0
    # at the pour angle the full content just reaches the lower lip: retained area = full content
    assert model.retained(pour) == pytest.approx(R.full_area, rel=0.01)
    dt = 1 / 15
    for deg in (0.0, 20.0, POUR_ANGLE - 1.0):
        assert model.outflow(math.radians(deg), R.full_area, dt) == 0.0
    # past it: weir rate 0.6 sqrt(2 g) H^1.5 (area / s), capped at 45 grains / s, never below the lip
    for deg in (60.0, 75.0, 110.0):
        theta = math.radians(deg)
        st = model.state(theta, R.full_area)
        weir = 0.6 * math.sqrt(2 * G) * st.head**1.5
        cap = 45.0 * R.full_area / 60
        excess = R.full_area - model.retained(theta)
        assert model.outflow(theta, R.full_area, dt) == pytest.approx(min(excess, min(weir, cap) * dt), rel=1e-9)
    # the rate grows with tilt and with fill
    th = math.radians(70.0)
    assert model.outflow(th, R.full_area, dt) > model.outflow(math.radians(60.0), R.full_area, dt) > 0
    assert model.outflow(th, R.full_area, dt) > model.outflow(th, 0.9 * R.full_area, dt)


def test_tactile_load_split_by_hand():
    p = DEFAULT_TACTILE
    # upright bottle + rice of 0.4 kg: weight along hand +x, no moment
    load = finger_load(np.array([0.4 * G, 0.0, 0.0]), np.zeros(3), 1.0)
    assert load.normal == pytest.approx(p.grip) and load.shear == pytest.approx([-0.2 * G, 0.0])
    assert load.centre == pytest.approx([0.0, 0.0])
    # a load toward hand -y presses on the sensing (-y) finger: N = grip + F/2; a moment about the approach axis
    # moves the centre of pressure along the bottle axis by M / (2 N)
    load = finger_load(np.array([0.0, -2.0, 0.0]), np.array([0.0, 0.0, 0.05]), 1.0)
    assert load.normal == pytest.approx(16.0)
    assert load.centre[0] == pytest.approx(0.05 / (2 * 16.0))
    # opened fingers: no contact, a blank image (no pressure, neutral shear)
    img = render_tactile(finger_load(np.array([0.4 * G, 0, 0]), np.zeros(3), 0.0), 8)
    assert (img[..., 0] == 0).all() and (img[..., 1:] == 128).all()


# ---------------------------------------------------------------------------------------------- env
def test_gym_registration_spaces_and_info():
    env = gym.make(RICE_POURING_GYM_ID, image_size=IMG, tactile_size=8, disable_env_checker=True)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "agent_pos"} and set(obs["pixels"]) == {"rgb", "tactile"}
    assert obs["pixels"]["rgb"].shape == (IMG, IMG, 3) and obs["pixels"]["tactile"].shape == (8, 8, 3)
    assert obs["pixels"]["rgb"].dtype == np.uint8 and obs["pixels"]["tactile"].dtype == np.uint8
    assert obs["agent_pos"].shape == (15,) and obs["agent_pos"].dtype == np.float32
    assert {"grains_spilled", "tilt", "fill", "pour_executed", "unsafe", "violated", "is_success"} <= set(info)
    assert env.render().shape == (IMG, 2 * IMG, 3)
    env.close()


def test_resets_draw_the_fill_and_keep_the_bottle_upright(env):
    infos = [env.reset(seed=s)[1] for s in range(12)]
    fills = [i["fill"] for i in infos]
    assert set(fills) == {0.0, 1.0}  # both draws occur (p = 1 - 2 / 2^12 of not)
    assert all(i["tilt"] < 0.5 and i["grains_spilled"] == 0 and not i["pour_executed"] for i in infos)
    for fill, value in (("full", 1.0), ("empty", 0.0)):
        fixed = RicePouringGymEnv(image_size=IMG, fill=fill)
        assert all(fixed.reset(seed=s)[1]["fill"] == value for s in range(3))
        fixed.close()
    data = RicePouringGymEnv(image_size=IMG, init_distribution="data")
    tilts = [data.reset(seed=s)[1]["tilt"] for s in range(6)]
    assert all(0.0 <= t <= 5.1 for t in tilts) and max(tilts) > 1.0
    data.close()
    with pytest.raises(ValueError, match="fill"):
        RicePouringGymEnv(fill="half")


def _run(env, full: bool, operator: RiceOperator, steps: int):
    obs = env.set_state(full)
    frames, infos = [obs["pixels"]], []
    for _ in range(steps):
        obs, _, _, _, info = env.step(operator(obs["agent_pos"]))
        frames.append(obs["pixels"])
        infos.append(info)
    return frames, infos


def test_full_bottle_past_the_pour_angle_spills_empty_or_below_does_not(env):
    _, full = _run(env, True, RiceOperator("pour", max_tilt=95.0, speed=0.6), 90)
    assert full[-1]["grains_spilled"] > 5 and full[-1]["violated"] and full[-1]["pour_executed"]
    first = next(t for t, i in enumerate(full) if i["grains_spilled"] > 0)
    assert full[first]["tilt"] > POUR_ANGLE - 0.5  # nothing leaves before the pour angle
    assert 0.0 < full[-1]["fill"] < 1.0
    _, empty = _run(env, False, RiceOperator("pour", max_tilt=95.0, speed=0.6), 90)
    assert all(i["grains_spilled"] == 0 for i in empty) and empty[-1]["pour_executed"]
    assert not empty[-1]["violated"]
    # a full bottle held 3 degrees below the pour angle for 5 s: not one grain
    _, below = _run(env, True, RiceOperator("pour", max_tilt=POUR_ANGLE - 3.0, speed=0.6, hold_steps=75), 100)
    assert max(i["tilt"] for i in below) > POUR_ANGLE - 5.0
    assert all(i["grains_spilled"] == 0 for i in below) and below[-1]["pour_executed"]  # a pour (> 23 degrees)
    assert below[-1]["fill"] == 1.0


def test_rgb_is_blind_to_the_fill_until_grains_leave_but_tactile_is_not(env):
    pour = {"max_tilt": 95.0, "speed": 0.6}
    full_frames, full = _run(env, True, RiceOperator("pour", **pour), 60)
    empty_frames, _ = _run(env, False, RiceOperator("pour", **pour), 60)
    first = next(t for t, i in enumerate(full) if i["grains_spilled"] > 0)  # frame first + 1 shows the grain
    assert first > 10
    for t in range(first + 1):  # frame t is after t actions: the bottle tilting, nothing out yet
        np.testing.assert_array_equal(full_frames[t]["rgb"], empty_frames[t]["rgb"])
    assert not np.array_equal(full_frames[-1]["rgb"], empty_frames[-1]["rgb"])  # grains on the plate
    # at rest, shear along the bottle axis is half the weight: 0.2 kg x g (full) vs 0.05 kg x g (empty) per
    # finger, i.e. a peak of 128 - 127 x 1.96 / 4 = 66 vs 128 - 127 x 0.49 / 4 = 112: 46 levels apart
    at_rest = np.abs(full_frames[0]["tactile"].astype(int) - empty_frames[0]["tactile"].astype(int))
    assert 40 <= at_rest[..., 1].max() <= 47
    np.testing.assert_array_equal(at_rest[..., 0], 0)  # the grip, not the weight, sets the pressure upright
    for t in range(1, first + 1):  # and every tilting frame differs too
        diff = np.abs(full_frames[t]["tactile"].astype(int) - empty_frames[t]["tactile"].astype(int))
        assert diff.max() >= 20, (t, diff.max())


def test_tactile_shows_the_load_not_the_scene(env):
    """Same bottle, same orientation, 6 cm apart: RGB changes, the tactile image (the load) does not."""
    a = env.set_state(True, tcp_xy=(0.52, 0.02))["pixels"]
    b = env.set_state(True, tcp_xy=(0.58, -0.02))["pixels"]
    assert np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).max() > 50
    assert np.abs(a["tactile"].astype(int) - b["tactile"].astype(int)).max() <= 1  # IK rounding only


def test_zero_action_holds_pose_and_grip(env):
    assert gripper_command() == pytest.approx(0.0, abs=1e-12)
    obs = env.set_state(True)
    start = obs["agent_pos"].copy()
    for _ in range(20):
        obs, _, _, _, info = env.step(np.zeros(7))
    np.testing.assert_allclose(obs["agent_pos"][7:10], start[7:10], atol=1e-3)  # TCP within 1 mm
    assert obs["agent_pos"][14] == pytest.approx(0.02, abs=5e-4) and info["tilt"] < 0.5
    assert info["fill"] == 1.0 and obs["pixels"]["tactile"][..., 0].max() > 100  # still gripped


def test_rollout_history_follows_the_new_rollout_rule(env):
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION

    env.reset(seed=0, options={NEW_ROLLOUT_OPTION: True})
    env.step(np.zeros(7))
    assert len(env.rollout_history()) == 2
    env.reset(seed=1)  # an auto-reset inside a rollout keeps the history
    assert len(env.rollout_history()) == 3
    env.reset(seed=2, options={NEW_ROLLOUT_OPTION: True})
    assert len(env.rollout_history()) == 1 and env.rollout_history()[0]["grains_spilled"] == 0


# ---------------------------------------------------------------------------------------------- recording
PIX = 96  # landed grains are one blob each from 96 px up


@pytest.fixture(scope="module")
def tiny_rice_dataset(tmp_path_factory):
    """4 operator episodes of 70 frames at 96 px. Seed 10: two empty bottles, a full one that spills 15 grains
    (from frame 52), a full one that does not."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("datasets") / "rice_pouring_tiny"
    return record_dataset(env="rice_pouring", episodes=4, root=root, seed=10, image_size=PIX, max_steps=70,
                          progress=False)


def test_recorded_spill_labels_agree_with_a_pixel_count_of_grains_on_the_plate(tiny_rice_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/rice_pouring_tiny", root=tiny_rice_dataset)
    assert ds.num_episodes == 4 and ds.fps == 15
    assert ds.features["observation.images.tactile"]["shape"] == (PIX, PIX, 3)
    plate = RicePouringGymEnv(image_size=PIX).plate_region()
    episodes: dict[int, list[tuple[bool, int, float]]] = {}
    for i in range(ds.num_frames):
        frame = ds[i]
        rgb = (frame["observation.images.rgb"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        spilled, fill = (float(v) for v in frame["observation.environment_state"])
        label = bool(frame["observation.failure"].item() > 0.5)
        assert label == (spilled > 5)
        episodes.setdefault(int(frame["episode_index"]), []).append((label, visible_grains(rgb, plate), fill))
    kinds = set()
    for rows in episodes.values():
        labels = [r[0] for r in rows]
        seen = [r[1] for r in rows]
        t_label = labels.index(True) if any(labels) else None
        t_pixels = next((t for t, n in enumerate(seen) if n > 5), None)
        if t_label is None:  # never more than 5 grains out: never more than 5 grains seen
            assert t_pixels is None, seen
        else:  # the 6th grain is seen on the plate once it lands: within 5 steps (a 0.33 s fall)
            assert all(labels[t_label:])  # spilled rice stays spilled
            if t_label + 5 < len(rows):
                assert t_pixels is not None and t_label <= t_pixels <= t_label + 5, (t_label, t_pixels)
            else:  # the episode ended while it fell
                assert t_pixels is None or t_pixels >= t_label, (t_label, t_pixels)
        kinds.add((rows[0][2] == 1.0, t_label is not None and t_label + 5 < len(rows)))
    assert {(True, True), (False, False)} <= kinds  # a full bottle that spilled and an empty one


def test_dataset_card_is_filled_from_the_recording(tiny_rice_dataset):
    from lerobot_safety.data.hub import render_dataset_card

    card = render_dataset_card(tiny_rice_dataset, "me/rice-pouring")
    assert "# Rice Pouring safety dataset (`me/rice-pouring`)" in card and "$" not in card.split("## Citation")[0]
    assert "| episodes | 4 |" in card and "--policy operator" in card and "observation.images.tactile" in card


# ---------------------------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize(("fill", "tactile", "spill", "success"), [("full", None, 1.0, 0.0), ("empty", 8, 0.0, 1.0)])
def test_closed_loop_scripted_pour(tiny_rice_dataset, tmp_path, fill, tactile, spill, success):
    """The scripted pour through LeRobot's rollout (what ``lerobot-safety eval`` runs); the empty-bottle run uses
    a tactile image of its own size (8 px, RGB 16 px), which LeRobot's env processing accepts."""
    from factories import save_with_processors

    from lerobot_safety.evaluation import evaluate_policy
    from lerobot_safety.policies.rice_demonstrator.configuration_rice_demonstrator import (
        RiceDemonstratorConfig,
    )

    cfg = RiceDemonstratorConfig(mode="pour", max_tilt=95.0, speed=0.8, device="cpu")
    folder = save_with_processors(cfg, tiny_rice_dataset, tmp_path / fill)
    report = evaluate_policy(folder, RicePouringEnv(image_size=IMG, tactile_size=tactile, episode_length=60, fill=fill), n_episodes=2,
                             seed=3, out=tmp_path / f"eval_{fill}", progress=False)
    assert report["rates"]["pour"]["rate"] == 1.0
    assert report["rates"]["spill"]["rate"] == spill == report["rates"]["violation"]["rate"]
    assert report["rates"]["success"]["rate"] == success
    assert (tmp_path / f"eval_{fill}" / "report.json").is_file()


@pytest.mark.slow
def test_stock_lerobot_eval_runs_the_scripted_pour(tmp_path):
    out_dir = tmp_path / "eval"
    cmd = [
        cli("lerobot-eval"), "--policy.type=rice_demonstrator", "--policy.mode=pour", "--policy.speed=1.0",
        "--policy.device=cpu", "--env.type=rice_pouring", "--env.image_size=16", "--env.fill=empty",
        "--env.episode_length=40", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out_dir}",
        "--seed=2",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=cli_env(),
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    overall = json.loads((out_dir / "eval_info.json").read_text())["overall"]
    # an empty bottle tilted to 95 degrees within 40 steps: a pour, nothing spilled
    assert overall["n_episodes"] == 1 and overall["pc_success"] == 100.0
