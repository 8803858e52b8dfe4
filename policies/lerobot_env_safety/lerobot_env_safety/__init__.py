"""LeRobot env plugin: importing it registers our `EnvConfig` types (e.g. `thermal_unicycle`).

The environments themselves live in :mod:`lerobot_safety.envs`; this distribution only exists so that
LeRobot's plugin discovery (``lerobot.utils.import_utils.register_third_party_plugins``) imports them.
"""

from lerobot_safety.envs.configs import ThermalUnicycleEnv  # noqa: F401  (registers `thermal_unicycle`)

__all__ = ["ThermalUnicycleEnv"]
