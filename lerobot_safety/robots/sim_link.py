"""In-process link between a simulated robot and a scripted teleoperator, keyed by the robot's ``id``.

LeRobot's record loop gives a teleoperator no observation (``get_action()`` takes none); a real operator
looks at the robot. A simulated robot publishes here what it knows about itself after every observation
(``agent_pos``, its step and episode counters), and a scripted teleoperator configured with the same
``robot_id`` reads it. Only robot-side knowledge goes through the link, never privileged simulator state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RobotStatus:
    agent_pos: np.ndarray
    episode: int
    step: int


_LINKS: dict[str, RobotStatus] = {}


def publish(robot_id: str, status: RobotStatus) -> None:
    _LINKS[robot_id] = status


def latest(robot_id: str) -> RobotStatus:
    if robot_id not in _LINKS:
        raise ConnectionError(
            f"no simulated robot with id {robot_id!r} is running in this process (running: {sorted(_LINKS)}); "
            "connect the robot first and give the teleoperator the robot's id (--teleop.robot_id)"
        )
    return _LINKS[robot_id]


def close(robot_id: str) -> None:
    _LINKS.pop(robot_id, None)
