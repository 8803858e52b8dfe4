"""Simulated case studies as gymnasium environments, registered at import.

Registration happens at package import so that LeRobot's async (forkserver) vector-env workers, which
re-import this package when they unpickle the env factory, see the environments too.
"""

from gymnasium.envs.registration import register, registry

THERMAL_UNICYCLE_GYM_ID = "lerobot_safety/ThermalUnicycle-v0"

if THERMAL_UNICYCLE_GYM_ID not in registry:
    register(
        id=THERMAL_UNICYCLE_GYM_ID,
        entry_point="lerobot_safety.envs.thermal_unicycle:ThermalUnicycleGymEnv",
    )

ENV_GYM_IDS = {"thermal_unicycle": THERMAL_UNICYCLE_GYM_ID}

__all__ = ["ENV_GYM_IDS", "THERMAL_UNICYCLE_GYM_ID"]
