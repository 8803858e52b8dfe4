"""LeRobot teleoperator plugin of ``lerobot_safety`` (a thin distribution: it only imports the library's
registrations).

LeRobot's plugin discovery imports every installed distribution whose name starts with
``lerobot_teleoperator_``; importing this one registers the ``TeleoperatorConfig`` types of
:mod:`lerobot_safety.teleoperators` (e.g. ``--teleop.type=wax_scripted_teleop``).
"""

from lerobot_safety.teleoperators import TELEOPERATOR_TYPES

__all__ = ["TELEOPERATOR_TYPES"]
