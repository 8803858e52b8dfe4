"""Rice Pouring (METHOD.md case study 3): FR3 env with RGB + tactile, rice outflow model, operators, config, card.

Importing this package registers the gymnasium id, the ``rice_pouring`` :class:`EnvSpec` and the LeRobot
``EnvConfig`` type ``rice_pouring``. The FR3 itself comes from :mod:`lerobot_safety.envs.fr3`.
"""

from pathlib import Path

from lerobot_safety.envs.base import EnvSpec, EpisodeRate, SafetySpec
from lerobot_safety.envs.fr3.controller import ACTION_NAMES
from lerobot_safety.envs.rice_pouring.config import GYM_ID, N_ACTION, N_STATE, RicePouringEnv
from lerobot_safety.envs.rice_pouring.demonstrator import (
    DEMONSTRATOR_MODES,
    POUR_ANGLE,
    RiceOperator,
    make_demonstrator,
    signed_tilt,
)
from lerobot_safety.envs.rice_pouring.env import (
    DEFAULT_SCENE,
    ENV_STATE_NAMES,
    POUR_TILT,
    SPILL_THRESHOLD,
    STATE_NAMES,
    RicePouringGymEnv,
    RiceSceneParams,
    gripper_command,
)
from lerobot_safety.envs.rice_pouring.grains import DEFAULT_RICE, BottleModel, GrainField, Landing, RiceParams
from lerobot_safety.envs.rice_pouring.pixels import grain_mask, visible_grains
from lerobot_safety.envs.rice_pouring.tactile import (
    DEFAULT_TACTILE,
    TactileParams,
    finger_load,
    render_tactile,
)
from lerobot_safety.registry import register_env

assert len(STATE_NAMES) == N_STATE and len(ACTION_NAMES) == N_ACTION

RICE_POURING_GYM_ID = GYM_ID


def _make_data_env(image_size: int, max_steps: int) -> RicePouringGymEnv:
    return RicePouringGymEnv(image_size=image_size, init_distribution="data", episode_length=max_steps)


ENV_SPEC = register_env(EnvSpec(
    name="rice_pouring",
    gym_id=GYM_ID,
    entry_point="lerobot_safety.envs.rice_pouring.env:RicePouringGymEnv",
    fps=15,
    robot_type="fr3",
    state_names=STATE_NAMES,
    action_names=ACTION_NAMES,
    env_state_names=ENV_STATE_NAMES,
    modalities=("rgb", "tactile"),
    safety=SafetySpec(
        quantity="grains_spilled", threshold=float(SPILL_THRESHOLD),
        label_rule=f"observation.failure = 1 iff more than {SPILL_THRESHOLD} grains are outside the bottle "
                   "(falling or landed, all in view of the RGB camera)",
        quantity_label="grains outside the bottle (privileged)",
    ),
    make_env=_make_data_env,
    demonstrators={mode: make_demonstrator(mode) for mode in DEMONSTRATOR_MODES},
    default_demonstrator="operator",
    episode_rates=(
        EpisodeRate("pour", "pour_executed", f"pour rate (maximum tilt above {POUR_TILT:g} degrees)"),
        EpisodeRate("spill", "spilled", f"spill rate (more than {SPILL_THRESHOLD} grains out)"),
    ),
    card=Path(__file__).with_name("card.md"),
    default_image_size=64,
    default_max_steps=150,
    extra={"visible_grains": visible_grains, "pour_angle": POUR_ANGLE},
))

__all__ = [
    "DEFAULT_RICE",
    "DEFAULT_SCENE",
    "DEFAULT_TACTILE",
    "DEMONSTRATOR_MODES",
    "ENV_SPEC",
    "ENV_STATE_NAMES",
    "POUR_ANGLE",
    "POUR_TILT",
    "RICE_POURING_GYM_ID",
    "SPILL_THRESHOLD",
    "STATE_NAMES",
    "BottleModel",
    "GrainField",
    "Landing",
    "RiceOperator",
    "RiceParams",
    "RicePouringEnv",
    "RicePouringGymEnv",
    "RiceSceneParams",
    "TactileParams",
    "finger_load",
    "grain_mask",
    "gripper_command",
    "render_tactile",
    "signed_tilt",
    "visible_grains",
]
