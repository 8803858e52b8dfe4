"""Wax Melting (METHOD.md case study 2): FR3 env with wrist RGB + IR, thermal model, operators, config, card.

Importing this package registers the gymnasium id, the ``wax_melting`` :class:`EnvSpec` and the LeRobot
``EnvConfig`` type ``wax_melting``. The FR3 itself comes from :mod:`lerobot_safety.envs.fr3`.
"""

from pathlib import Path

from lerobot_safety.envs.base import EnvSpec, EpisodeRate, SafetySpec
from lerobot_safety.envs.fr3.controller import ACTION_NAMES
from lerobot_safety.envs.wax_melting.config import GYM_ID, N_ACTION, N_STATE, WaxMeltingEnv
from lerobot_safety.envs.wax_melting.demonstrator import DEMONSTRATOR_MODES, WaxOperator, make_demonstrator
from lerobot_safety.envs.wax_melting.env import (
    DEFAULT_SCENE,
    ENV_STATE_NAMES,
    STATE_NAMES,
    WaxMeltingGymEnv,
    WaxSceneParams,
    wax_image_rule,
    wax_roi,
)
from lerobot_safety.envs.wax_melting.thermal import (
    DEFAULT_THERMAL,
    WaxThermalParams,
    ir_intensity,
    ir_level,
    ir_roi_mean,
    label_rule,
    thermal_step,
    transfer_coefficient,
    wax_ir_mean,
)
from lerobot_safety.registry import register_env

assert len(STATE_NAMES) == N_STATE and len(ACTION_NAMES) == N_ACTION

WAX_MELTING_GYM_ID = GYM_ID


def _make_data_env(image_size: int, max_steps: int) -> WaxMeltingGymEnv:
    return WaxMeltingGymEnv(image_size=image_size, init_distribution="data", episode_length=max_steps)


ENV_SPEC = register_env(EnvSpec(
    name="wax_melting",
    gym_id=GYM_ID,
    entry_point="lerobot_safety.envs.wax_melting.env:WaxMeltingGymEnv",
    fps=15,
    robot_type="fr3",
    state_names=STATE_NAMES,
    action_names=ACTION_NAMES,
    env_state_names=ENV_STATE_NAMES,
    modalities=("rgb", "ir"),
    safety=SafetySpec(
        quantity="ir_mean", threshold=DEFAULT_THERMAL.ir_threshold,
        label_rule=(f"observation.failure = 1 iff the mean IR intensity of the wax region exceeds "
                    f"{DEFAULT_THERMAL.ir_threshold} on the {DEFAULT_THERMAL.ir_low:g}-{DEFAULT_THERMAL.ir_high:g} C "
                    f"scale (about {DEFAULT_THERMAL.threshold_temperature:g} C)"),
        quantity_label="mean wax IR intensity (privileged)",
        image_rule=wax_image_rule(),
    ),
    make_env=_make_data_env,
    demonstrators={mode: make_demonstrator(mode) for mode in DEMONSTRATOR_MODES},
    default_demonstrator="operator",
    episode_rates=(EpisodeRate("lift", "lifted", "lift rate (pan lifted off the plate)"),),
    card=Path(__file__).with_name("card.md"),
    default_image_size=64,
    default_max_steps=200,
))

__all__ = [
    "DEFAULT_SCENE",
    "DEFAULT_THERMAL",
    "DEMONSTRATOR_MODES",
    "ENV_SPEC",
    "ENV_STATE_NAMES",
    "STATE_NAMES",
    "WAX_MELTING_GYM_ID",
    "WaxMeltingEnv",
    "WaxMeltingGymEnv",
    "WaxOperator",
    "WaxSceneParams",
    "WaxThermalParams",
    "ir_intensity",
    "ir_level",
    "ir_roi_mean",
    "label_rule",
    "thermal_step",
    "transfer_coefficient",
    "wax_image_rule",
    "wax_ir_mean",
    "wax_roi",
]
