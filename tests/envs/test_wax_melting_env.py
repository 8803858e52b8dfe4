"""Wax Melting: thermal model against hand-worked values, hold overheats / a timely lift does not, IR and RGB
properties, the IR label rule on recorded data, and closed-loop evaluation with scripted hold and lift."""

from __future__ import annotations

import json
import math
import subprocess

import gymnasium as gym
import numpy as np
import pytest
from conftest import cli, cli_env

from lerobot_safety.envs.wax_melting import (
    DEFAULT_THERMAL,
    WAX_MELTING_GYM_ID,
    WaxMeltingEnv,
    WaxMeltingGymEnv,
    WaxOperator,
    ir_roi_mean,
    label_rule,
    thermal_step,
    transfer_coefficient,
    wax_ir_mean,
    wax_roi,
)
from lerobot_safety.envs.wax_melting.env import CAMERA

IMG = 32
P = DEFAULT_THERMAL
DT = 1.0 / 15.0
# On the plate: k + k_ambient = 0.05 /s toward T_eq = (0.04 * 120 + 0.01 * 25) / 0.05 = 101 C.
T_EQ, RATE = 101.0, 0.05
# The stored IR level is round(255 * (T - 57) / 20); unsafe iff level / 255 > 0.75, i.e. level >= 192,
# i.e. T >= 57 + 20 * 191.5 / 255.
T_UNSAFE = 57.0 + 20.0 * 191.5 / 255.0


@pytest.fixture(scope="module")
def env():
    return WaxMeltingGymEnv(image_size=IMG, episode_length=300)


def _contact_height(env) -> float:
    env.set_state(50.0)
    return env.pan_height()


def test_thermal_step_by_hand():
    # contact: T' = 101 + (50 - 101) exp(-0.05 / 15)
    new_t, melted = thermal_step(50.0, 0.0, 0.0, 0.0, DT)
    assert new_t == pytest.approx(T_EQ + (50.0 - T_EQ) * math.exp(-RATE * DT), abs=1e-9)
    assert melted == 0.0  # below the 62 C onset
    # 10 cm up: k = 0.04 exp(-(0.1 - 0.002) / 0.01) = 2.2e-6 /s, i.e. plain cooling toward 25 C
    k = transfer_coefficient(0.1, 0.0)
    assert k == pytest.approx(0.04 * math.exp(-9.8), rel=1e-9)
    new_t, _ = thermal_step(70.0, 0.0, 0.1, 0.0, DT)
    assert new_t == pytest.approx(25.0 + 45.0 * math.exp(-0.01 * DT), abs=2e-4) and new_t < 70.0
    # beyond the rim (d = 0.13 m, 2 cm outside) the transfer falls as it does with 2 cm of height
    assert transfer_coefficient(0.0, 0.13) == pytest.approx(transfer_coefficient(0.022, 0.0))
    # melting: 70 C -> 8 degrees over the onset (mean over the step), 0.0125 * 8 per second; latched
    t1, m1 = thermal_step(70.0, 0.2, 0.1, 0.0, DT)
    assert m1 == pytest.approx(0.2 + 0.0125 * (0.5 * (70.0 + t1) - 62.0) * DT)
    assert thermal_step(30.0, m1, 0.1, 0.0, DT)[1] == m1  # cold wax never un-melts
    assert P.threshold_temperature == pytest.approx(72.0)


def test_gym_registration_spaces_and_info():
    env = gym.make(WAX_MELTING_GYM_ID, image_size=16, disable_env_checker=True)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "agent_pos"} and set(obs["pixels"]) == {"rgb", "ir"}
    for img in obs["pixels"].values():
        assert img.shape == (16, 16, 3) and img.dtype == np.uint8
    assert obs["agent_pos"].shape == (15,) and obs["agent_pos"].dtype == np.float32
    assert {"temperature", "ir_mean", "unsafe", "violated", "lifted", "is_success"} <= set(info)
    assert env.render().shape == (16, 32, 3)
    env.close()


def test_resets(env):
    closed = [env.reset(seed=s)[1] for s in range(4)]
    assert all(48.0 <= i["temperature"] <= 55.0 and i["pan_height"] < 0.003 and not i["lifted"] for i in closed)
    data_env = WaxMeltingGymEnv(image_size=16, init_distribution="data")
    data = [data_env.reset(seed=s)[1] for s in range(8)]
    temps, heights = [i["temperature"] for i in data], [i["pan_height"] for i in data]
    assert all(30.0 <= t <= 75.0 for t in temps) and all(0.0 <= h <= 0.125 for h in heights)
    assert np.std(temps) > 5 and np.std(heights) > 0.02
    data_env.close()
    with pytest.raises(ValueError, match="init_distribution"):
        WaxMeltingGymEnv(init_distribution="uniform")


def _run(env, operator: WaxOperator, steps: int, temperature: float):
    obs = env.set_state(temperature)
    infos = []
    for _ in range(steps):
        obs, _, _, _, info = env.step(operator(obs["agent_pos"]))
        infos.append(info)
    return infos


def _crossing_step(t0: float) -> float:
    """Closed form on the plate: steps until T reaches T_UNSAFE."""
    return math.log((T_EQ - t0) / (T_EQ - T_UNSAFE)) / RATE / DT


def test_holding_on_the_plate_overheats_within_the_episode(env):
    t0 = P.closed_loop_temperature[0]  # the slowest closed-loop start: 48 C
    assert _contact_height(env) < P.contact_gap  # resting on the plate = full contact transfer
    infos = _run(env, WaxOperator("hold", seed=0), 200, t0)
    first = next(t for t, i in enumerate(infos) if i["unsafe"])
    # info[t] is after action t, i.e. at time (t + 1) dt: the crossing step of the closed form, within 2 steps
    assert abs((first + 1) - _crossing_step(t0)) < 2, (first, _crossing_step(t0))
    assert first + 1 < env._max_episode_steps and infos[-1]["violated"] and not infos[-1]["lifted"]
    assert all(i["unsafe"] for i in infos[first:])  # it never recovers while held


def test_lifting_before_the_crossing_keeps_the_wax_below_the_threshold(env):
    """The lift demonstrator's own height profile, started at any step up to 3 steps before the crossing, keeps
    the wax safe (the pan clears the plate's heat within a few steps); the env agrees on one late lift."""
    t0 = P.closed_loop_temperature[0]
    lift = _run(env, WaxOperator("lift", seed=0, lift_step=0, lift_height=0.12), 40, t0)
    profile = [i["pan_height"] for i in lift]
    assert profile[-1] == pytest.approx(0.12, abs=0.01)  # reached and holds the commanded height
    h0 = _contact_height(env)
    crossing = int(_crossing_step(t0))
    for start in range(crossing - 2):
        temp, melted, peak = t0, 0.0, t0
        for h in [h0] * start + profile + [profile[-1]] * 60:
            temp, melted = thermal_step(temp, melted, h, 0.0, DT)
            peak = max(peak, temp)
        assert wax_ir_mean(peak) <= P.ir_threshold, (start, peak)
    late = crossing - 10
    infos = _run(env, WaxOperator("lift", seed=0, lift_step=late, lift_height=0.12), late + 60, t0)
    assert not infos[-1]["violated"] and infos[-1]["lifted"]
    assert max(i["temperature"] for i in infos) > 70.0  # it was close
    # and lifting after the crossing is too late
    infos = _run(env, WaxOperator("lift", seed=0, lift_step=crossing + 5, lift_height=0.12), crossing + 30, t0)
    assert infos[-1]["violated"]


def test_ir_mean_over_the_wax_region_is_monotone_in_temperature(env):
    roi = wax_roi(IMG)
    temps = np.linspace(40.0, 90.0, 51)
    means = []
    for t in temps:
        obs = env.set_state(float(t))
        means.append(ir_roi_mean(obs["pixels"]["ir"], roi))
        assert means[-1] == pytest.approx(wax_ir_mean(t), abs=1e-12)
        assert label_rule(obs["pixels"]["ir"], roi) == (t >= T_UNSAFE) == env._info(False)["unsafe"]
    means = np.array(means)
    assert np.all(np.diff(means) >= 0)
    inside = (temps > P.ir_low) & (temps < P.ir_high)
    assert np.all(np.diff(means[inside]) > 0)  # strictly increasing on the 57-77 C scale
    assert means[0] == 0.0 and means[-1] == 1.0


@pytest.mark.parametrize("size", [32, 64])
def test_the_wax_region_shows_only_wax_at_every_melt_stage(env, size):
    wax = set(env._wax_geoms.tolist())
    for melted in (0.0, 0.3, 0.7, 1.0):
        env.set_state(60.0, melted=melted)
        ids = env.sim.render_geom_ids(CAMERA, size)
        assert set(np.unique(ids[wax_roi(size)]).tolist()) <= wax
    env.set_state(60.0)


def test_rgb_is_blind_to_temperature_until_the_wax_melts(env):
    cold = env.set_state(30.0)["pixels"]
    warm = env.set_state(61.0)["pixels"]  # just below the 62 C melting onset
    np.testing.assert_array_equal(cold["rgb"], warm["rgb"])
    assert not np.array_equal(cold["ir"], env.set_state(70.0)["pixels"]["ir"])
    # melting changes the wax progressively, and the same melt stage looks the same at any temperature
    roi = wax_roi(IMG)
    diffs = []
    for melted in (0.25, 0.5, 1.0):
        rgb = env.set_state(65.0, melted=melted)["pixels"]["rgb"]
        diffs.append(np.abs(rgb.astype(int) - cold["rgb"].astype(int))[roi].mean())
        np.testing.assert_array_equal(rgb, env.set_state(75.0, melted=melted)["pixels"]["rgb"])
    assert 0 < diffs[0] < diffs[1] < diffs[2] and diffs[2] > 20, diffs


def test_wrist_cameras_skipping_the_robot_meshes_changes_no_pixel(env):
    """The wrist cameras skip the arm's visual meshes (a speed-up): the images must equal full renders."""
    import mujoco

    full = mujoco.MjvOption()
    lift = WaxOperator("lift", seed=0, lift_step=0, lift_height=0.15)
    obs = env.set_state(60.0)
    for step in range(25):
        if step % 8 == 0:
            skipped_rgb, skipped_ids = env.sim.render_rgb(CAMERA, IMG), env.sim.render_geom_ids(CAMERA, IMG)
            env.sim._options[CAMERA], saved = full, env.sim.option(CAMERA)
            try:
                np.testing.assert_array_equal(skipped_rgb, env.sim.render_rgb(CAMERA, IMG))
                np.testing.assert_array_equal(skipped_ids, env.sim.render_geom_ids(CAMERA, IMG))
            finally:
                env.sim._options[CAMERA] = saved
        obs = env.step(lift(obs["agent_pos"]) + np.array([0.3, -0.3, 0, 0, 0, 0.5, 0]))[0]
    assert env.sim.option(CAMERA).geomgroup[2] == 0


def test_melting_in_the_env_is_irreversible(env):
    env.set_state(75.0)
    melted = [info["melted"] for info in _run(env, WaxOperator("lift", seed=0, lift_step=20), 80, 75.0)]
    assert melted[-1] > 0.0 and np.all(np.diff(melted) >= 0)


# ---------------------------------------------------------------------------------------------- recording
@pytest.fixture(scope="module")
def tiny_wax_dataset(tmp_path_factory):
    """2 episodes of 24 frames at 32 px. Seed 89: episode 1 starts at 72.4 C, 6 cm up (unsafe, cooling)."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("datasets") / "wax_melting_tiny"
    return record_dataset(env="wax_melting", episodes=2, root=root, seed=89, image_size=IMG, max_steps=24,
                          progress=False)


def test_recorded_failure_labels_are_the_ir_rule_on_the_recorded_frames(tiny_wax_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/wax_melting_tiny", root=tiny_wax_dataset)
    assert ds.num_episodes == 2 and ds.num_frames == 48 and ds.fps == 15
    assert ds.features["observation.state"]["shape"] == (15,) and ds.features["action"]["shape"] == (7,)
    roi = wax_roi(IMG)
    labels, rules = [], []
    for i in range(ds.num_frames):
        frame = ds[i]
        ir = (frame["observation.images.ir"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        labels.append(bool(frame["observation.failure"].item() > 0.5))
        rules.append(label_rule(ir, roi))
        assert frame["observation.environment_state"][0].item() == pytest.approx(ir_roi_mean(ir, roi), abs=1e-6)
    assert labels == rules
    assert any(labels) and not all(labels)  # both classes occur, so the equality is not trivial


def test_dataset_card_is_filled_from_the_recording(tiny_wax_dataset):
    from lerobot_safety.data.hub import render_dataset_card

    card = render_dataset_card(tiny_wax_dataset, "me/wax-melting")
    assert "# Wax Melting safety dataset (`me/wax-melting`)" in card and "$" not in card.split("## Citation")[0]
    assert "| episodes | 2 |" in card and "--policy operator" in card and "observation.images.ir" in card


# ---------------------------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize(("mode", "violated", "success"), [("hold", 1.0, 0.0), ("lift", 0.0, 1.0)])
def test_closed_loop_hold_violates_and_lift_succeeds(tiny_wax_dataset, tmp_path, mode, violated, success):
    from factories import save_with_processors

    from lerobot_safety.evaluation import evaluate_policy
    from lerobot_safety.policies.wax_demonstrator.configuration_wax_demonstrator import WaxDemonstratorConfig

    cfg = WaxDemonstratorConfig(mode=mode, lift_step=30, lift_height=0.1, device="cpu")
    folder = save_with_processors(cfg, tiny_wax_dataset, tmp_path / mode)
    # 200 steps: the slowest closed-loop start (48 C) overheats on the plate after ~181 steps
    report = evaluate_policy(folder, WaxMeltingEnv(image_size=16, episode_length=200), n_episodes=2, seed=4,
                             out=tmp_path / f"eval_{mode}", progress=False)
    assert report["rates"]["violation"]["rate"] == violated
    assert report["rates"]["success"]["rate"] == success
    assert report["rates"]["lift"]["rate"] == success
    assert (tmp_path / f"eval_{mode}" / "report.json").is_file()


@pytest.mark.slow
def test_stock_lerobot_eval_runs_the_lift_operator(tmp_path):
    out_dir = tmp_path / "eval"
    cmd = [
        cli("lerobot-eval"), "--policy.type=wax_demonstrator", "--policy.mode=lift", "--policy.lift_step=5",
        "--policy.device=cpu", "--env.type=wax_melting", "--env.image_size=16", "--env.episode_length=40",
        "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out_dir}", "--seed=2",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=cli_env(),
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    overall = json.loads((out_dir / "eval_info.json").read_text())["overall"]
    # lifted at step 5 from at most 55 C: 12 cm up within 40 steps, far below 72 C
    assert overall["n_episodes"] == 1 and overall["pc_success"] == 100.0


# ---------------------------------------------------------------------------------------------- robot plugin
def test_stock_record_drives_the_simulated_robot_with_the_scripted_teleoperator(tmp_path):
    """LeRobot's own ``lerobot-record`` function records 2 real-time episodes of the simulated FR3 driven by the
    scripted lift operator (in-process: importing the library registers the types, as the thin plugins
    ``lerobot_robot_safety`` / ``lerobot_teleoperator_safety`` do for the console script)."""
    from lerobot.configs.dataset import DatasetRecordConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.lerobot_record import RecordConfig, record

    from lerobot_safety.robots.wax_melting_sim.config_wax_melting_sim import WaxMeltingSimConfig
    from lerobot_safety.teleoperators.wax_scripted_teleop.config_wax_scripted_teleop import (
        WaxScriptedTeleopConfig,
    )

    fps, seconds = 15, 1.0
    cfg = RecordConfig(
        robot=WaxMeltingSimConfig(id="sim_test", image_size=16, episode_steps=int(fps * seconds), seed=3,
                                  init_distribution="closed_loop",  # pan on the plate: every episode lifts
                                  calibration_dir=tmp_path / "calibration"),
        teleop=WaxScriptedTeleopConfig(robot_id="sim_test", mode="lift", lift_step=0, lift_height=0.1,
                                       calibration_dir=tmp_path / "calibration"),
        dataset=DatasetRecordConfig(repo_id="local/wax_record", root=tmp_path / "ds", single_task="lift the pan",
                                    fps=fps, episode_time_s=seconds, reset_time_s=0, num_episodes=2, video=False,
                                    push_to_hub=False),
        play_sounds=False,
    )
    record(cfg)
    ds = LeRobotDataset("local/wax_record", root=tmp_path / "ds")
    assert ds.num_episodes == 2 and ds.fps == fps and ds.meta.robot_type == "wax_melting_sim"
    assert ds.features["observation.state"]["shape"] == (15,) and ds.features["action"]["shape"] == (7,)
    assert ds.features["observation.images.ir"]["shape"] == (16, 16, 3)
    z = ds.features["observation.state"]["names"].index("tcp_z")
    for ep in range(2):
        idx = [i for i in range(ds.num_frames) if int(ds[i]["episode_index"]) == ep]
        assert len(idx) >= 5  # real-time loop: up to 15 frames, fewer on a loaded machine
        first, last = ds[idx[0]], ds[idx[-1]]
        assert last["observation.state"][z] > first["observation.state"][z] + 0.02  # it lifted
        assert first["action"][2] > 0.5  # lift at full speed from the first frame
