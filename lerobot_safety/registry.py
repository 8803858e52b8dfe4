"""Name -> specification registries for envs and studies, filled by the sub-packages that define them.

An env package (``lerobot_safety/envs/<name>/``) calls :func:`register_env` with its
:class:`~lerobot_safety.envs.base.EnvSpec` when it is imported; a study package
(``lerobot_safety/reproduce/studies/<name>/``) calls :func:`register_study`. Generic code (recording, the
CLI's choices, closed-loop summaries, ``reproduce``) only ever looks specs up here, so adding an env or a
study is adding files. Tests may register throw-away entries (:meth:`Registry.register` with
``replace=True`` and :meth:`Registry.unregister`).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Generic, TypeVar

T = TypeVar("T")

__all__ = ["ENVS", "STUDIES", "Registry", "get_env", "get_study", "register_env", "register_study"]


class Registry(Generic[T]):
    """An ordered ``name -> spec`` mapping whose lookups fail with the list of what is registered."""

    def __init__(self, kind: str):
        self.kind = kind
        self._items: dict[str, T] = {}

    def register(self, name: str, spec: T, replace: bool = False) -> T:
        if not name or not name.replace("_", "").isalnum():
            raise ValueError(f"{self.kind} name must be a non-empty identifier, got {name!r}")
        if name in self._items and not replace and self._items[name] is not spec:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        self._items[name] = spec
        return spec

    def unregister(self, name: str) -> None:
        self._items.pop(name, None)

    def get(self, name: str) -> T:
        try:
            return self._items[name]
        except KeyError:
            raise ValueError(f"unknown {self.kind} {name!r}; registered: {', '.join(self.names()) or 'none'}") from None

    def names(self) -> list[str]:
        return list(self._items)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._items))

    def __len__(self) -> int:
        return len(self._items)


ENVS: Registry = Registry("env")
STUDIES: Registry = Registry("study")


def register_env(spec, replace: bool = False):
    """Register an :class:`~lerobot_safety.envs.base.EnvSpec` under ``spec.name`` (and its gymnasium id)."""
    from gymnasium.envs.registration import register, registry

    if spec.gym_id not in registry:
        register(id=spec.gym_id, entry_point=spec.entry_point)
    return ENVS.register(spec.name, spec, replace=replace)


def get_env(name: str):
    import lerobot_safety.envs  # noqa: F401  (the built-in envs register at import)

    return ENVS.get(name)


def register_study(spec, replace: bool = False):
    """Register a :class:`~lerobot_safety.reproduce.base.StudySpec` under ``spec.name``."""
    return STUDIES.register(spec.name, spec, replace=replace)


def get_study(name: str):
    import lerobot_safety.reproduce.studies  # noqa: F401  (the built-in studies register at import)

    return STUDIES.get(name)
