"""LeRobot env plugin of ``lerobot_safety`` (a thin distribution: it only imports the library's registrations).

LeRobot's plugin discovery imports every installed distribution whose name starts with ``lerobot_env_``;
importing this one registers the ``EnvConfig`` types of every env in :mod:`lerobot_safety.envs`.
"""

from lerobot_safety.envs import env_names

__all__ = ["env_names"]
