"""LeRobot ``Teleoperator`` types that script an operator for our simulated robots (one sub-package each).

Importing this package registers every type with LeRobot's ``TeleoperatorConfig``; the thin plugin
distribution ``lerobot_teleoperator_safety`` only imports it, so that the stock ``lerobot-record`` finds
``--teleop.type=wax_scripted_teleop``.
"""

import importlib
import pkgutil

TELEOPERATOR_TYPES = tuple(m.name for m in pkgutil.iter_modules(__path__) if m.ispkg)

for _type in TELEOPERATOR_TYPES:
    importlib.import_module(f"{__name__}.{_type}.config_{_type}")

__all__ = ["TELEOPERATOR_TYPES"]
