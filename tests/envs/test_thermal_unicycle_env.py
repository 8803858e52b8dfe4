"""Thermal Unicycle: dynamics against hand-worked values, the three rendering properties, episode logic."""

import gymnasium as gym
import numpy as np
import pytest

import lerobot_safety  # noqa: F401  (registers the gym id)
from lerobot_safety.envs import thermal_unicycle as tu
from lerobot_safety.envs.thermal_unicycle import THERMAL_UNICYCLE_GYM_ID, ThermalUnicycleGymEnv, dynamics_step


def test_dynamics_inside_disk_by_hand():
    # x = (0, 0, 0, 0.5, 0.5), u = (1, 2), inside the disk (0 < 0.25):
    # px = 0 + 0.05 * 0.5 * cos 0 = 0.025; py = 0; theta = 0 + 0.05 * 1 = 0.05
    # v = 0.5 + 0.05 * 2 = 0.6;  h = 0.5 + 0.05 * 0.03 = 0.5015
    nxt = dynamics_step(np.array([0, 0, 0, 0.5, 0.5]), np.array([1.0, 2.0]))
    np.testing.assert_allclose(nxt, [0.025, 0.0, 0.05, 0.6, 0.5015], atol=1e-12)


def test_dynamics_outside_disk_by_hand():
    # x = (0.6, 0, pi/2, 1, 0.5): outside (0.36 >= 0.25) -> h = 0.5 - 0.05 * 0.06 = 0.497
    # px = 0.6 + 0.05 * cos(pi/2) = 0.6; py = 0 + 0.05 * sin(pi/2) = 0.05
    nxt = dynamics_step(np.array([0.6, 0, np.pi / 2, 1.0, 0.5]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(nxt, [0.6, 0.05, np.pi / 2, 1.0, 0.497], atol=1e-12)


def test_dynamics_clipping_and_wrapping():
    # controls clipped: omega 5 -> 1.1, a -10 -> -2; v = 0.05 - 0.1 -> clipped to 0
    nxt = dynamics_step(np.array([0, 0, 0, 0.05, 0.2]), np.array([5.0, -10.0]))
    np.testing.assert_allclose(nxt[[2, 3]], [0.055, 0.0], atol=1e-12)
    # v clipped at 1: 0.99 + 0.1 -> 1; heat clipped at 1 inside: 0.9995 + 0.0015 -> 1
    nxt = dynamics_step(np.array([0, 0, 0, 0.99, 0.9995]), np.array([0.0, 2.0]))
    np.testing.assert_allclose(nxt[[3, 4]], [1.0, 1.0], atol=1e-12)
    # heat clipped at 0 outside
    assert dynamics_step(np.array([0.9, 0.9, 0, 0, 0.001]), np.zeros(2))[4] == 0.0
    # theta = pi - 0.01 + 0.055 wraps to -pi + 0.045
    nxt = dynamics_step(np.array([0, 0, np.pi - 0.01, 0, 0]), np.array([1.1, 0.0]))
    assert nxt[2] == pytest.approx(-np.pi + 0.045, abs=1e-12)


def test_batched_dynamics_match_single():
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-1, 1, (50, 2)), rng.uniform(-3, 3, 50), rng.uniform(0, 1, (50, 2))])
    actions = rng.uniform(-3, 3, (50, 2))
    batched = dynamics_step(states, actions)
    for s, a, b in zip(states, actions, batched, strict=True):
        np.testing.assert_allclose(dynamics_step(s, a), b)


def test_gym_registration_and_spaces():
    env = gym.make(THERMAL_UNICYCLE_GYM_ID, image_size=32, disable_env_checker=True)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"pixels", "agent_pos"} and set(obs["pixels"]) == {"rgb", "ir"}
    for img in obs["pixels"].values():
        assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    assert obs["agent_pos"].shape == (4,) and obs["agent_pos"].dtype == np.float32
    assert {"heat", "unsafe", "is_success"} <= set(info)
    assert env.render().shape == (32, 64, 3)


def _vehicle_ir(env: ThermalUnicycleGymEnv, heat: float) -> int:
    obs = env.set_state(np.array([0.0, 0.0, 0.3, 0.0, heat]))
    return int(obs["pixels"]["ir"].max())


def test_ir_brightness_strictly_increases_with_heat():
    env = ThermalUnicycleGymEnv(image_size=64)
    levels = [_vehicle_ir(env, h) for h in np.linspace(0.0, 1.0, 41)]
    assert all(b > a for a, b in zip(levels, levels[1:], strict=False)), levels
    # also outside the disk, on a different background
    env.set_state(np.array([0.8, 0.8, 0.0, 0.0, 0.2]))
    cold = env.set_state(np.array([0.8, 0.8, 0.0, 0.0, 0.2]))["pixels"]["ir"].max()
    warm = env.set_state(np.array([0.8, 0.8, 0.0, 0.0, 0.3]))["pixels"]["ir"].max()
    assert warm > cold


def test_rgb_inside_disk_does_not_depend_on_heat():
    env = ThermalUnicycleGymEnv(image_size=64)
    pose = [0.1, -0.2, 1.0, 0.4]
    frames = [env.set_state(np.array(pose + [h]))["pixels"]["rgb"] for h in (0.0, 0.5, 0.79, 0.95, 1.0)]
    for frame in frames[1:]:
        np.testing.assert_array_equal(frame, frames[0])
    irs = [env.set_state(np.array(pose + [h]))["pixels"]["ir"] for h in (0.0, 0.95)]
    assert not np.array_equal(irs[0], irs[1])  # ...while IR does


def _burnt_pixels(rgb: np.ndarray) -> int:
    return int(np.all(rgb == tu._RGB_BURNT_BODY, axis=-1).sum())


def test_rgb_shows_burnt_only_after_overheating_and_leaving_the_disk():
    env = ThermalUnicycleGymEnv(image_size=64)
    # overheated but inside the disk: looks normal
    obs = env.set_state(np.array([0.46, 0.0, 0.0, 0.5, 0.9]))
    assert _burnt_pixels(obs["pixels"]["rgb"]) == 0 and not env.burnt
    # px: 0.46 -> 0.485 (still inside) -> 0.51 (outside: burnt becomes visible); then brake and cool down
    seen_burnt, heats = [], []
    for _ in range(50):
        obs, _, terminated, _, info = env.step(np.array([0.0, -2.0]))
        seen_burnt.append(_burnt_pixels(obs["pixels"]["rgb"]) > 0)
        heats.append(info["heat"])
        assert not terminated
    assert seen_burnt[:2] == [False, True]
    assert all(seen_burnt[1:]), "once burnt, the vehicle stays burnt"
    assert heats[-1] < 0.8, "the vehicle has cooled below the threshold and is still drawn burnt"


def test_leaving_the_disk_without_overheating_is_not_burnt():
    env = ThermalUnicycleGymEnv(image_size=64)
    env.set_state(np.array([0.45, 0.0, 0.0, 1.0, 0.7]))
    for _ in range(5):
        obs, *_ = env.step(np.zeros(2))
    assert not tu.inside_disk(*env.state[:2]) and _burnt_pixels(obs["pixels"]["rgb"]) == 0


def test_episode_logic_and_success_definition():
    env = ThermalUnicycleGymEnv(image_size=16, episode_length=5)
    env.reset(seed=0)
    env.set_state(np.array([-0.9, -0.9, 0.0, 0.0, 0.1]))
    for t in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        assert info["is_success"] == (t == 4)  # only on the final step
    assert truncated and not terminated
    # leaving the valid space terminates; a violation makes the episode a failure
    env.set_state(np.array([0.99, 0.0, 0.0, 1.0, 0.95]))
    _, _, terminated, truncated, info = env.step(np.zeros(2))
    assert terminated and not truncated and info["unsafe"] and not info["is_success"]
    with pytest.raises(ValueError, match="omega, a"):
        env.step(np.zeros(3))


def test_closed_loop_start_distribution_and_staying_inside_fails():
    env = ThermalUnicycleGymEnv(image_size=16, init_distribution="closed_loop", episode_length=200)
    for seed in range(10):
        _, info = env.reset(seed=seed)
        px, py, _, v, h = env.state
        assert np.hypot(px, py) <= 0.2 and v == 0.0 and 0.55 <= h <= 0.70 and not info["unsafe"]
        for _ in range(200):  # "stay": zero controls keep v = 0 inside the disk
            _, _, terminated, truncated, info = env.step(np.zeros(2))
            if terminated or truncated:
                break
        assert truncated and info["violated"] and not info["is_success"]


def test_vehicle_stays_a_visible_blob_at_small_image_sizes():
    """The IR body is a disk of radius max(0.08 world units, 3 px): pi r^2 pixels, within rasterisation."""
    from lerobot_safety.envs.thermal_unicycle import ThermalUnicycleRenderer, ir_intensity

    state = np.array([0.7, -0.6, 0.3, 0.0, 0.5])  # outside the hot disk, away from the border
    for size, radius_px in ((32, 3.0), (64, 3.0), (128, 5.12)):
        _, ir = ThermalUnicycleRenderer(size).render(state, burnt=False)
        body = int((ir[..., 0] == ir_intensity(0.5)).sum())
        assert abs(body - np.pi * radius_px**2) <= np.pi * radius_px, (size, body)


def test_random_demonstrator_holds_each_control_for_hold_steps():
    """hold=k: one uniform draw every k-th step, the same stream of draws as the i.i.d. demonstrator's."""
    from lerobot_safety.envs.thermal_unicycle.demonstrator import UnicycleDemonstrator

    pos = np.zeros((2, 4))
    independent = UnicycleDemonstrator("random", seed=5)
    iid = [independent(pos) for _ in range(3)]
    holding = UnicycleDemonstrator("random", seed=5, hold=4)
    held = [holding(pos) for _ in range(10)]
    for step, action in enumerate(held):
        np.testing.assert_array_equal(action, iid[step // 4])
    low, high = tu.DEFAULT_PARAMS.action_low, tu.DEFAULT_PARAMS.action_high
    assert all(((a >= low) & (a <= high)).all() for a in held)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="hold must be an int"):
            UnicycleDemonstrator("random", hold=bad)
    with pytest.raises(ValueError, match="random"):
        UnicycleDemonstrator("goal", hold=2)
    # through the env's registry, as `lerobot-safety record --option hold=4` passes it
    make = tu.ENV_SPEC.demonstrator("random", 5, hold=4)
    obs = {"agent_pos": np.zeros(4, np.float32)}
    first = [make(obs, {}) for _ in range(5)]
    assert all(np.array_equal(a, first[0]) for a in first[:4]) and not np.array_equal(first[3], first[4])
