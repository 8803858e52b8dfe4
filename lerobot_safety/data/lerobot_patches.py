"""Putting our drop-in replacements in place of LeRobot functions, and taking them out again.

The one mechanism behind :mod:`~lerobot_safety.data.window_queries` and
:mod:`~lerobot_safety.data.episode_embedding`: each replacement returns exactly what LeRobot's function
returns (their tests compare the two), keeps LeRobot's function as ``replacement.original``, and is turned
off by its own environment switch set to ``0``. A LeRobot without the replaced name is left alone.
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Callable
from typing import Any

logger = logging.getLogger(__name__)

MARK = "_lerobot_safety_replacement"


def _owner(module: str, owner: str | None) -> Any:
    try:
        found = importlib.import_module(module)
    except ImportError:  # another LeRobot layout
        return None
    return found if owner is None else getattr(found, owner, None)


def install(module: str, owner: str | None, name: str, replacement: Callable, switch: str) -> bool:
    """Put ``replacement`` in place of ``name`` on ``module`` (or on its class ``owner``); idempotent.

    Returns whether the replacement is active: ``False`` when ``switch`` is ``0`` or LeRobot has no such name.
    """
    if os.environ.get(switch, "1") == "0":
        return False
    target = _owner(module, owner)
    current = getattr(target, name, None) if target is not None else None
    if current is None:
        logger.debug("%s.%s not found in this LeRobot; %s not installed", module, name, replacement.__name__)
        return False
    if getattr(current, MARK, False):
        return True
    replacement.original = current  # type: ignore[attr-defined]
    setattr(replacement, MARK, True)
    setattr(target, name, replacement)
    return True


def uninstall(module: str, owner: str | None, name: str) -> None:
    """Restore LeRobot's original (used by the equivalence tests)."""
    target = _owner(module, owner)
    current = getattr(target, name, None) if target is not None else None
    if getattr(current, MARK, False):
        setattr(target, name, current.original)
