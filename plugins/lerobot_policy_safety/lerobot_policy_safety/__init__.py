"""LeRobot policy plugin of ``lerobot_safety`` (a thin distribution: it only imports the library's registrations).

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_`` in
``lerobot-train`` / ``lerobot-eval``; importing this one registers all policy types of
:mod:`lerobot_safety.policies` (and our env types).
"""

import lerobot_safety.policies  # noqa: F401  (registers our policy and env types)
from lerobot_safety.policies import POLICY_TYPES

__all__ = ["POLICY_TYPES"]
