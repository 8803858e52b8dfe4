"""LeRobot policy plugin of ``lerobot_safety``.

LeRobot imports this package (its distribution name starts with ``lerobot_policy_``) in
``lerobot-train`` / ``lerobot-eval``; importing it registers every policy type defined here. Each policy
type ``<type>`` follows LeRobot's convention of three sibling modules: ``configuration_<type>.py``
(the draccus config, registered with ``PreTrainedConfig.register_subclass``), ``modeling_<type>.py``
(the ``<Name>Policy`` class) and ``processor_<type>.py`` (``make_<type>_pre_post_processors``).
The env types are registered by the sibling plugin ``lerobot_env_safety``, imported here as well so
that a policy config referring to our envs always finds them. Importing it also installs the grouped
window queries of :mod:`lerobot_safety.data.window_queries` (same tensors, several times faster loading).
"""

import importlib
import pkgutil

import lerobot_safety.envs.configs  # noqa: F401  (registers our EnvConfig types)
from lerobot_safety.data import window_queries

window_queries.install()

# Import every configuration module so that each policy type registers itself with draccus.
for _module in pkgutil.iter_modules(__path__):
    if _module.name.startswith("configuration_"):
        importlib.import_module(f"{__name__}.{_module.name}")
