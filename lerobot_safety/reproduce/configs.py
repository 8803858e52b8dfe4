"""The ready ``lerobot-train`` configs each study ships (package data: ``studies/<study>/configs/*.json``).

A shipped config holds only what differs from the defaults of LeRobot's ``TrainPipelineConfig`` and of
the policy type it names (draccus fills in the rest), so a default is written once, in its dataclass.
Refer to one as ``<study>/<name>``, e.g. ``thermal_unicycle/rssm_mm_cpu``;
``lerobot-safety configs thermal_unicycle/rssm_mm_cpu`` prints its path for
``lerobot-train --config_path``.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["config_path", "resolve_train_config", "shipped_configs"]


def _studies_dir() -> Path:
    return Path(str(files("lerobot_safety.reproduce.studies")))


def shipped_configs() -> dict[str, dict[str, Path]]:
    """``{study: {name: path}}`` of every shipped config, sorted by study and name."""
    found: dict[str, dict[str, Path]] = {}
    for path in sorted(_studies_dir().glob("*/configs/*.json")):
        found.setdefault(path.parent.parent.name, {})[path.stem] = path
    return found


def config_path(name: str) -> Path:
    """The absolute path of the shipped config ``<study>/<name>`` (``.json`` optional)."""
    study, sep, stem = name.removesuffix(".json").partition("/")
    configs = shipped_configs()
    if not sep or study not in configs or stem not in configs[study]:
        known = ", ".join(f"{s}/{n}" for s, names in configs.items() for n in names)
        raise ValueError(f"no shipped config {name!r}; shipped configs: {known}")
    return configs[study][stem]


def resolve_train_config(path: str | Path, *args: str):
    """The ``TrainPipelineConfig`` that ``lerobot-train --config_path=PATH ARGS...`` parses (not validated).

    Registers LeRobot's and our policy types first; ``args`` are ``--key=value`` overrides.
    """
    import draccus
    import lerobot.policies  # noqa: F401  (LeRobot's policy types, e.g. diffusion)
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_safety.policies  # noqa: F401  (our policy types)

    return draccus.parse(TrainPipelineConfig, config_path=str(path), args=list(args))
