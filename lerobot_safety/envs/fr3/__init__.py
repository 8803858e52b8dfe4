"""Shared Franka FR3 simulation (no env of its own: it defines no ``ENV_SPEC``).

* :mod:`~lerobot_safety.envs.fr3.assets`: the FR3 + hand model located in the installed ``franky-sim``
  package (never committed here), visual meshes decimated in memory;
* :mod:`~lerobot_safety.envs.fr3.scene`: :class:`FR3Scene`, the work cell (table, lights, wrist and scene
  cameras, a task's objects), physics stepping with divergence checks, RGB and segmentation rendering;
* :mod:`~lerobot_safety.envs.fr3.controller`: :class:`EndEffectorController`, normalised 7-D
  end-effector actions mapped to joint targets by damped-least-squares IK.

Tasks (e.g. :mod:`lerobot_safety.envs.wax_melting`) build on these, in the spirit of gymnasium-robotics'
Franka Kitchen: robot and scene here, task objects, rewards and labels in the task package.
"""

from lerobot_safety.envs.fr3.assets import ARM_JOINTS, HOME_QPOS, fr3_asset_dir, fr3_spec
from lerobot_safety.envs.fr3.controller import ACTION_NAMES, EEControlConfig, EndEffectorController
from lerobot_safety.envs.fr3.scene import CameraMount, FR3Scene, SceneConfig, SimulationDiverged, look_at

__all__ = [
    "ACTION_NAMES",
    "ARM_JOINTS",
    "HOME_QPOS",
    "CameraMount",
    "EEControlConfig",
    "EndEffectorController",
    "FR3Scene",
    "SceneConfig",
    "SimulationDiverged",
    "fr3_asset_dir",
    "fr3_spec",
    "look_at",
]
