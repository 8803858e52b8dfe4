"""LeRobot robot plugin of ``lerobot_safety`` (a thin distribution: it only imports the library's registrations).

LeRobot's plugin discovery imports every installed distribution whose name starts with ``lerobot_robot_``
(``lerobot-record``, ``lerobot-teleoperate``); importing this one registers the ``RobotConfig`` types of
:mod:`lerobot_safety.robots` (e.g. ``--robot.type=wax_melting_sim``).
"""

from lerobot_safety.robots import ROBOT_TYPES

__all__ = ["ROBOT_TYPES"]
