"""Our LeRobot policy types, one sub-package each (``configuration_/modeling_/processor_<type>.py``).

Importing this package registers every policy type with draccus (``PreTrainedConfig.register_subclass``)
and our env types with LeRobot's ``EnvConfig``; LeRobot then resolves ``modeling_<type>`` /
``processor_<type>`` next to each configuration module by its naming convention. It also installs the
grouped window queries of :mod:`lerobot_safety.data.window_queries` (same tensors, faster loading). The
thin plugin distribution ``lerobot_policy_safety`` only imports this package, so that LeRobot's plugin
discovery (which imports distributions named ``lerobot_policy_*``) finds our types.
"""

import importlib
import pkgutil

import lerobot_safety.envs  # noqa: F401  (registers our env types and their EnvConfig types)
from lerobot_safety.data import window_queries

window_queries.install()

POLICY_TYPES = tuple(m.name for m in pkgutil.iter_modules(__path__) if m.ispkg)

for _type in POLICY_TYPES:
    importlib.import_module(f"{__name__}.{_type}.configuration_{_type}")
