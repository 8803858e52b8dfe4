"""Simulated case studies as gymnasium envs, one sub-package each, registered at import.

Every sub-package of this package that defines an env registers its :class:`~lerobot_safety.envs.base.EnvSpec`
(and its gymnasium id and LeRobot ``EnvConfig`` type) when imported; importing this package imports them
all, so adding an env is adding a folder. Registration happens at package import so that LeRobot's async
(forkserver) vector-env workers, which re-import this package when they unpickle the env factory, see the
environments too. Sub-packages whose name starts with ``_`` and shared simulation cores that register
nothing (they have no ``ENV_SPEC``) are imported too but stay silent.
"""

import importlib
import pkgutil

from lerobot_safety.registry import ENVS

for _mod in pkgutil.iter_modules(__path__):
    if _mod.ispkg and not _mod.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_mod.name}")


def env_names() -> list[str]:
    """Names of the registered envs (``record --env`` / ``--env.type`` choices)."""
    return ENVS.names()


__all__ = ["ENVS", "env_names"]
