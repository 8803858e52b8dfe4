"""LeRobot ``Robot`` types over our simulations, one sub-package each (``config_<type>.py`` + ``<type>.py``).

Importing this package registers every type with LeRobot's ``RobotConfig`` (draccus choice registry), so
the stock ``lerobot-record`` can drive a simulated robot like a real one (``--robot.type=wax_melting_sim``).
The thin plugin distribution ``lerobot_robot_safety`` only imports this package. :mod:`.sim_link` is how a
scripted teleoperator (:mod:`lerobot_safety.teleoperators`) sees the simulated robot's state in-process.
"""

import importlib
import pkgutil

ROBOT_TYPES = tuple(m.name for m in pkgutil.iter_modules(__path__) if m.ispkg)

for _type in ROBOT_TYPES:
    importlib.import_module(f"{__name__}.{_type}.config_{_type}")

__all__ = ["ROBOT_TYPES"]
