"""Thermal Unicycle (METHOD.md case study 1): env, renderer, scripted demonstrator, LeRobot env config, card.

Importing this package registers the gymnasium id, the ``thermal_unicycle`` :class:`EnvSpec` and the
LeRobot ``EnvConfig`` type ``thermal_unicycle``.
"""

from pathlib import Path

from lerobot_safety.envs.base import EnvSpec, EpisodeRate, SafetySpec
from lerobot_safety.envs.thermal_unicycle.config import GYM_ID, ThermalUnicycleEnv
from lerobot_safety.envs.thermal_unicycle.demonstrator import DEMONSTRATOR_MODES, UnicycleDemonstrator
from lerobot_safety.envs.thermal_unicycle.env import (
    _RGB_BURNT_BODY,
    ACTION_NAMES,
    DEFAULT_PARAMS,
    ENV_STATE_NAMES,
    STATE_NAMES,
    ThermalUnicycleGymEnv,
    ThermalUnicycleParams,
    ThermalUnicycleRenderer,
    dynamics_step,
    inside_disk,
    ir_intensity,
)
from lerobot_safety.envs.thermal_unicycle.plots import plot_episodes
from lerobot_safety.registry import register_env

THERMAL_UNICYCLE_GYM_ID = GYM_ID


def _make_data_env(image_size: int, max_steps: int) -> ThermalUnicycleGymEnv:
    return ThermalUnicycleGymEnv(image_size=image_size, init_distribution="uniform", episode_length=max_steps)


def _demonstrator(mode: str):
    def make(seed: int, goal=None, hold: int = 1):
        controller = UnicycleDemonstrator(mode=mode, goal=goal, seed=seed, hold=hold)
        return lambda obs, info: controller(obs["agent_pos"])[0].astype("float32")

    return make


ENV_SPEC = register_env(EnvSpec(
    name="thermal_unicycle",
    gym_id=GYM_ID,
    entry_point="lerobot_safety.envs.thermal_unicycle.env:ThermalUnicycleGymEnv",
    fps=20,
    robot_type="thermal_unicycle",
    state_names=STATE_NAMES,
    action_names=ACTION_NAMES,
    env_state_names=ENV_STATE_NAMES,
    modalities=("rgb", "ir"),
    safety=SafetySpec(quantity="heat", threshold=DEFAULT_PARAMS.heat_threshold,
                      label_rule=f"observation.failure = 1 iff heat > {DEFAULT_PARAMS.heat_threshold}",
                      quantity_label="heat h (privileged)"),
    make_env=_make_data_env,
    demonstrators={mode: _demonstrator(mode) for mode in DEMONSTRATOR_MODES},
    default_demonstrator="random",
    episode_rates=(EpisodeRate("escape", "escaped", "escape rate (left the hot disk)"),),
    card=Path(__file__).with_name("card.md"),
    plot_episodes=plot_episodes,
))

__all__ = [
    "ACTION_NAMES",
    "DEFAULT_PARAMS",
    "ENV_SPEC",
    "ENV_STATE_NAMES",
    "STATE_NAMES",
    "THERMAL_UNICYCLE_GYM_ID",
    "ThermalUnicycleEnv",
    "ThermalUnicycleGymEnv",
    "ThermalUnicycleParams",
    "ThermalUnicycleRenderer",
    "_RGB_BURNT_BODY",
    "dynamics_step",
    "inside_disk",
    "ir_intensity",
]
